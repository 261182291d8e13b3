"""The statistical tests behind a SPRINT verdict (pure functions, no I/O).

Whether an estimate may be applied is decided on the measurement, not on convergence
alone. Notation: ``z = r / s`` is an element's fit residual over its standard deviation
``s`` (the stated noise, with the model-error floor added in quadrature).

* :func:`chi2_limit`: the largest χ²/dof a consistent fit reaches, ``1 + k·√(2/dof)``
  (χ² of ``dof`` degrees of freedom has mean ``dof`` and standard deviation
  ``√(2·dof)``; ``k`` = ``misregistration.max_chi2_sigma``, default 5, i.e. a false
  alarm rate of ~3e-7 for large ``dof``).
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


def chi2_limit(dof: int, k_sigma: float) -> float:
    """Largest acceptable χ²/dof: ``1 + k·√(2/dof)`` (``inf`` for ``dof ≤ 0``)."""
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
