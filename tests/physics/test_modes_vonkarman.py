"""Von Kármán covariance and structure function against independent forms.

Truths: the phase variance as the integral of the published spectrum
Φ(f) = 0.022896 r0^(−5/3) (f² + L0⁻²)^(−11/6); Kolmogorov's 6.88 (r/r0)^(5/3) for r ≪ L0;
the Wiener–Khinchin relation B(r) = ∫ Φ(f) J0(2πfr) 2πf df.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0

from morfeo_calib.atmosphere.vonkarman import (
    KOLMOGOROV_SF_CONSTANT,
    opd_factor,
    phase_covariance,
    phase_variance,
    structure_function,
)

R0, L0 = 0.155, 25.0


def _psd(f):
    return 0.0228955 * R0 ** (-5 / 3) * (f * f + L0**-2) ** (-11 / 6)


def test_variance_is_the_integral_of_the_spectrum():
    ref, _ = quad(lambda f: 2 * math.pi * f * _psd(f), 0, np.inf, limit=400, epsrel=1e-11)
    assert phase_variance(R0, L0) == pytest.approx(ref, rel=1e-5)
    assert phase_variance(R0, L0) == pytest.approx(0.0863 * (L0 / R0) ** (5 / 3), rel=1e-3)
    assert KOLMOGOROV_SF_CONSTANT == pytest.approx(6.8839, rel=1e-4)


@pytest.mark.parametrize("r", [0.3, 2.0, 10.0, 40.0])
def test_covariance_is_the_hankel_transform_of_the_spectrum(r):
    # Gauss–Legendre panels narrower than a quarter period of J0 and than 1/(8 L0)
    xg, wg = np.polynomial.legendre.leggauss(16)
    edges = np.arange(0.0, 200.0 + 1e-9, min(0.25 / r, 0.125 / L0))
    half = 0.5 * np.diff(edges)
    f = (0.5 * (edges[:-1] + edges[1:]))[:, None] + half[:, None] * xg
    w = half[:, None] * wg
    total = float(np.sum(w * 2 * math.pi * f * _psd(f) * j0(2 * math.pi * f * r)))
    tail = 0.0  # beyond 200 /m: |integrand| < 1e-5 and oscillating, below the tolerance
    assert phase_covariance(np.array([r]), R0, L0)[0] == pytest.approx(total + tail, rel=2e-5)


def test_structure_function_limits_and_consistency():
    # Kolmogorov limit: r/L0 = 1e-15, the von Kármán correction ∝ (r/L0)^(1/3) is 1.5e-5
    for r in (1e-3, 0.05):
        d = structure_function(np.array([r]), R0, r / 1e-15)[0]
        assert d == pytest.approx(KOLMOGOROV_SF_CONSTANT * (r / R0) ** (5 / 3), rel=5e-5)
    # D = 2 (B(0) − B(r)) where no cancellation spoils the right-hand side
    rr = np.linspace(1.0, 60.0, 50)
    np.testing.assert_allclose(
        structure_function(rr, R0, L0),
        2 * (phase_variance(R0, L0) - phase_covariance(rr, R0, L0)),
        rtol=1e-10,
    )
    # continuous across the switch from the series to the closed form (x = 2)
    x_switch = 2 * L0 / (2 * math.pi)
    a, b = structure_function(np.array([x_switch * (1 - 1e-9), x_switch * (1 + 1e-9)]), R0, L0)
    assert a == pytest.approx(b, rel=1e-7)
    assert phase_covariance(np.array([0.0]), R0, L0)[0] == phase_variance(R0, L0)
    assert opd_factor(500e-9) == pytest.approx((500e-9 / (2 * math.pi)) ** 2)
