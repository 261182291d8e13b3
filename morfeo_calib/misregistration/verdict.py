"""The statistical tests behind a SPRINT verdict (pure functions, no I/O).

Whether an estimate may be applied is decided on the measurement, not on convergence
alone. Notation: ``z = r / s`` is an element's fit residual over its standard deviation
``s`` (the stated noise, with the model-error floor added in quadrature).

* :func:`chi2_bounds`: the range of χ²/dof a consistent fit reaches — the quantiles
  ``χ²_dof(p/2)/dof`` and ``χ²_dof(1 − p/2)/dof`` of the χ² distribution with ``dof``
  degrees of freedom (:mod:`scipy.stats`), at the false-alarm probability
  :func:`false_alarm` ``p = 2·Φ(−k)`` (``k`` = ``misregistration.max_chi2_sigma``,
  default 5: ``p ≈ 5.7e-7``, the two-sided tail of a Gaussian beyond ``k`` σ). Above the
  upper bound the model does not explain the data (a parameter not fitted, a wrong
  label, an understated noise); **below the lower bound the stated noise is larger than
  the scatter of the data** (an overstated noise hides a model error: ×10 makes any
  residual look consistent). Pair estimates use these bounds;
  :func:`chi2_limit`, ``1 + k·√(2/dof)`` (their Gaussian approximation for large
  ``dof``), is the cross-pair consistency's limit.
* :func:`robust_scale`: 1.4826 × the median absolute deviation (the standard deviation
  of Gaussian data, insensitive to a few gross errors).
* :func:`huber_weights`: IRLS weights ``min(1, c/|z|)`` (Huber's M-estimator; with
  ``c = 3`` the efficiency on Gaussian data is > 99 %, an element at 1000 σ weighs as
  one at 3 σ).
* :func:`outliers`: elements beyond ``max_outlier_sigma`` (default 8: on Gaussian data
  ~1e-15 per element); one is enough to make the estimate invalid — the data are
  corrupted (bit flips, a spike), not noisy.
"""

from __future__ import annotations

import math

import numpy as np

#: 1.4826 × MAD = σ for Gaussian data.
MAD_TO_SIGMA = 1.482602218505602


def false_alarm(k_sigma: float) -> float:
    """Two-sided false-alarm probability ``2·Φ(−k)`` of a ``k``-σ test."""
    from scipy.stats import norm

    return float(2.0 * norm.sf(float(k_sigma)))


def chi2_bounds(dof: int, k_sigma: float) -> tuple[float, float]:
    """``(lower, upper)`` bounds of χ²/dof at the false-alarm probability
    :func:`false_alarm` (``p/2`` on each side); ``(0, inf)`` for ``dof ≤ 0``."""
    if dof <= 0:
        return 0.0, math.inf
    from scipy.stats import chi2

    tail = 0.5 * false_alarm(k_sigma)
    return float(chi2.ppf(tail, dof)) / dof, float(chi2.isf(tail, dof)) / dof


def chi2_limit(dof: int, k_sigma: float) -> float:
    """Largest acceptable χ²/dof of the cross-pair consistency, ``1 + k·√(2/dof)``
    (``inf`` for ``dof ≤ 0``): the Gaussian approximation of :func:`chi2_bounds`' upper
    bound, stricter at small ``dof``, which the naming of a wrong label relies on."""
    return math.inf if dof <= 0 else 1.0 + float(k_sigma) * math.sqrt(2.0 / dof)


def robust_scale(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """``1.4826 · median(|x − median(x)|)`` along ``axis``."""
    x = np.asarray(x, dtype=float)
    med = np.median(x, axis=axis, keepdims=True)
    return MAD_TO_SIGMA * np.median(np.abs(x - med), axis=axis)


def huber_weights(z: np.ndarray, c: float) -> np.ndarray:
    """IRLS weights ``min(1, c/|z|)`` of normalised residuals ``z``."""
    a = np.abs(np.asarray(z, dtype=float))
    with np.errstate(divide="ignore"):
        return np.where(a > c, c / a, 1.0)


def outliers(z: np.ndarray, limit: float) -> tuple[int, float, tuple[int, ...]]:
    """``(count, largest |z|, index of the largest)`` of the elements with ``|z| > limit``
    (index into ``z``'s shape; ``(0, max|z|, ())`` when none)."""
    a = np.abs(np.asarray(z, dtype=float))
    a = np.where(np.isfinite(a), a, np.inf)
    n = int(np.count_nonzero(a > limit))
    k = np.unravel_index(int(np.argmax(a)), a.shape)
    return n, float(a[k]), tuple(int(i) for i in k) if n else ()
