"""Von Kármán phase statistics of the runner's own turbulence (independent of the
pipeline's :mod:`morfeo_calib.atmosphere`): the phase PSD, variance and structure function
at r0's wavelength, in radians and metres. Used by the screen generator
(:mod:`~morfeo_calib.runner.phase_screens`) and its column-by-column extension
(:mod:`~morfeo_calib.runner.screen_extension`).

D(r) = 2σ² [1 − 2^(1/6)/Γ(5/6) (2πr/L0)^(5/6) K_{5/6}(2πr/L0)] with σ² the variance of an
infinite screen, σ² = 0.0863 (L0/r0)^(5/3).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gamma, kv

#: PSD constant c_W = (24/5 Γ(6/5))^(5/6) Γ(11/6)² / (2 π^(11/3)) ≈ 0.0228956.
PSD_CONSTANT = (
    (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)
    * gamma(11.0 / 6.0) ** 2
    / (2.0 * math.pi ** (11.0 / 3.0))
)
#: Phase variance σ² / (L0/r0)^(5/3) ≈ 0.0863143.
VARIANCE_CONSTANT = (
    gamma(11.0 / 6.0)
    * gamma(5.0 / 6.0)
    / (2.0 * math.pi ** (8.0 / 3.0))
    * (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)
)


def von_karman_psd(f: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase PSD W(f) [rad² m²] at r0's wavelength; ``f`` [cycles/m] (scalar or array)."""
    f = np.asarray(f, dtype=float)
    return PSD_CONSTANT * r0_m ** (-5.0 / 3.0) * (f * f + outer_scale_m**-2) ** (-11.0 / 6.0)


def von_karman_variance(r0_m: float, outer_scale_m: float) -> float:
    """Phase variance [rad²] of an infinite von Kármán screen."""
    return VARIANCE_CONSTANT * (outer_scale_m / r0_m) ** (5.0 / 3.0)


def _bracket_series(z: np.ndarray, terms: int = 8) -> np.ndarray:
    """``1 − 2^(1/6)/Γ(5/6) z^(5/6) K_{5/6}(z)`` from the series of I_{±5/6}.

    With K_ν = π (I_{−ν} − I_ν) / (2 sin νπ) the k = 0 term of z^ν I_{−ν} cancels the 1
    exactly; summing the rest avoids the cancellation of the closed form at small z.
    """
    nu = 5.0 / 6.0
    pre = math.pi * 2.0 ** (1.0 / 6.0) / gamma(nu)
    q = (0.5 * z) ** 2
    pos = np.zeros_like(z)
    neg = np.zeros_like(z)
    for k in range(terms):
        pos += q**k / (math.factorial(k) * gamma(k + 1 + nu))
        if k:
            neg += q**k / (math.factorial(k) * gamma(k + 1 - nu))
    return pre * (2.0**-nu * z ** (2 * nu) * pos - 2.0**nu * neg)


def von_karman_structure_function(r: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase structure function D(r) [rad²] (closed form, module docstring); D(0) = 0.

    For 2πr/L0 < 0.1 the bracket is summed as a series (:func:`_bracket_series`).
    """
    r = np.asarray(r, dtype=float)
    z = 2.0 * math.pi * np.maximum(r, 1e-300) / outer_scale_m
    small = z < 0.1
    zl = np.where(small, 1.0, z)
    bracket = np.where(
        small,
        _bracket_series(np.where(small, z, 0.0)),
        1.0 - 2.0 ** (1.0 / 6.0) / gamma(5.0 / 6.0) * zl ** (5.0 / 6.0) * kv(5.0 / 6.0, zl),
    )
    d = 2.0 * von_karman_variance(r0_m, outer_scale_m) * bracket
    return np.where(r > 0, d, 0.0)
