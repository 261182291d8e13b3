"""Von Kármán phase statistics in real space: covariance and structure function.

Conventions: ``r0`` is the Fried parameter [m] at the wavelength the phase is expressed
at, ``L0`` the outer scale [m], ``r`` separation [m]. Phase is in rad² at that wavelength;
multiply by ``(λ/2π)²`` for OPD in m² (:func:`opd_factor`). The OPD statistics do not
depend on the wavelength because r0 ∝ λ^(6/5).

These are the real-space counterparts of the power spectrum
``Φ(f) = 0.022896 r0^(−5/3) (f² + L0^(−2))^(−11/6)``
(:func:`morfeo_calib.atmosphere.modal_covariance.von_karman_psd`):

* Covariance  ``B(r) = c_B (L0/r0)^(5/3) x^(5/6) K_{5/6}(x)``, ``x = 2π r / L0``,
  ``c_B = Γ(11/6) / (2^(5/6) π^(8/3)) · (24/5 Γ(6/5))^(5/6)``; ``B(0) ≈ 0.0858 (L0/r0)^(5/3)``.
* Structure function ``D(r) = 2 (B(0) − B(r))``, evaluated through the Bessel series at
  small ``x`` (no cancellation of two large numbers), → 6.88 (r/r0)^(5/3) for r ≪ L0.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gamma, kv

_NU = 5.0 / 6.0
_C_24 = (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)
#: Covariance constant c_B.
COV_CONSTANT = gamma(11.0 / 6.0) / (2.0**_NU * math.pi ** (8.0 / 3.0)) * _C_24
#: Kolmogorov structure-function constant 2 (24/5 Γ(6/5))^(5/6) ≈ 6.8839.
KOLMOGOROV_SF_CONSTANT = 2.0 * _C_24


def opd_factor(wavelength_m: float) -> float:
    """Factor ``(λ/2π)²`` turning phase variances [rad²] at ``λ`` into OPD variances [m²]."""
    return (wavelength_m / (2.0 * math.pi)) ** 2


def phase_variance(r0: float, L0: float) -> float:
    """Phase variance B(0) [rad²] = c_B 2^(−1/6) Γ(5/6) (L0/r0)^(5/3)."""
    return COV_CONSTANT * 2.0 ** (_NU - 1.0) * gamma(_NU) * (L0 / r0) ** (5.0 / 3.0)


def phase_covariance(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase covariance B(r) [rad²] at separations ``r`` [m] (closed form, Bessel K)."""
    r = np.abs(np.asarray(r, dtype=float))
    x = 2.0 * math.pi * r / L0
    out = np.empty_like(x)
    small = x < 1e-8
    out[small] = phase_variance(r0, L0)
    xs = x[~small]
    out[~small] = COV_CONSTANT * (L0 / r0) ** (5.0 / 3.0) * xs**_NU * kv(_NU, xs)
    return out


def _one_minus_scaled_k(x: np.ndarray, n_terms: int = 30) -> np.ndarray:
    """``x0 − x^ν K_ν(x)`` with ``x0 = lim_{x→0} x^ν K_ν(x)``, by the series of I_{±ν}.

    ``K_ν = π (I_{−ν} − I_ν) / (2 sin νπ)``; the k = 0 term of ``x^ν I_{−ν}`` is the limit
    and cancels analytically, so the remainder has no cancellation for small ``x``.
    """
    nu = _NU
    pre = math.pi / (2.0 * math.sin(nu * math.pi))
    h2 = (0.5 * x) ** 2
    term_neg = np.zeros_like(x)  # Σ_{k≥1} 2^ν (x/2)^{2k} / (k! Γ(k−ν+1))
    term_pos = np.zeros_like(x)  # Σ_{k≥0} 2^−ν x^{2ν} (x/2)^{2k} / (k! Γ(k+ν+1))
    p = np.ones_like(x)
    for k in range(n_terms):
        if k >= 1:
            p = p * h2 / k
            term_neg += 2.0**nu * p / gamma(k - nu + 1.0)
        term_pos += 2.0 ** (-nu) * x ** (2 * nu) * p / gamma(k + nu + 1.0)
    return pre * (term_neg - term_pos) * -1.0


def structure_function(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (B(0) − B(r)) [rad²], accurate for any r/L0."""
    r = np.abs(np.asarray(r, dtype=float))
    x = 2.0 * math.pi * r / L0
    scale = 2.0 * COV_CONSTANT * (L0 / r0) ** (5.0 / 3.0)
    out = np.empty_like(x)
    small = x < 2.0
    out[small] = scale * _one_minus_scaled_k(x[small])
    xl = x[~small]
    x0 = 2.0 ** (_NU - 1.0) * gamma(_NU)
    out[~small] = scale * (x0 - xl**_NU * kv(_NU, xl))
    return out
