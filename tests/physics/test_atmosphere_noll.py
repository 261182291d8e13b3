"""Acceptance: Noll 1976 Table IV and the von Kármán tip-tilt variance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, special

from morfeo_calib.atmosphere.modal_covariance import (
    piston_removed_variance,
    zernike_covariance,
)

#: Noll (1976) Table IV: Δ_J for J = 1…21, in units of (D/r0)^(5/3) rad².
NOLL_TABLE_IV = [
    1.0299, 0.582, 0.134, 0.111, 0.0880, 0.0648, 0.0587, 0.0525, 0.0463, 0.0401, 0.0377,
    0.0352, 0.0328, 0.0304, 0.0279, 0.0267, 0.0255, 0.0243, 0.0232, 0.0220, 0.0208,
]  # fmt: skip


@pytest.fixture(scope="module")
def residuals():
    d, r0 = 8.0, 0.1
    scale = (d / r0) ** (5 / 3)
    delta1 = piston_removed_variance(d, r0)
    var = np.diag(zernike_covariance(range(2, 22), d, r0))
    return np.concatenate([[delta1], delta1 - np.cumsum(var)]) / scale


@pytest.mark.parametrize("j", range(1, 22))
def test_noll_table_iv(residuals, j):
    assert residuals[j - 1] == pytest.approx(NOLL_TABLE_IV[j - 1], rel=0.03)


def test_von_karman_tip_tilt_against_independent_quadrature():
    """Tilt variance for L0 = 25 m, D = 38.5 m vs direct radial quadrature.

    The tilt filter is computed independently of the module: the Hankel transform of
    Z₂ = 2(r/R) cos θ over the disc by numerical quadrature,
    ``|Q(k)|² (azimuthal mean) = ½ [(4/R³) ∫₀^R r² J₁(2πkr) dr]²``, with the PSD
    ``0.0229 r0^(−5/3) (k² + 1/L0²)^(−11/6)``.
    """
    d, r0, l0 = 38.5, 0.15, 25.0
    radius = d / 2

    def psd(k):
        return 0.0229 * r0 ** (-5 / 3) * (k * k + l0**-2) ** (-11 / 6)

    def tilt_filter(k):
        h, _ = integrate.quad(lambda r: r * r * special.j1(2 * math.pi * k * r), 0, radius)
        return 0.5 * (4 / radius**3 * h) ** 2

    edges = np.linspace(0.0, 60.0 / d, 61)
    ref = sum(
        integrate.quad(lambda k: 2 * math.pi * k * psd(k) * tilt_filter(k), a, b, limit=100)[0]
        for a, b in zip(edges[:-1], edges[1:], strict=True)
    )
    c = zernike_covariance([2, 3], d, r0, l0)
    assert c[0, 0] == pytest.approx(ref, rel=0.02)
    assert c[1, 1] == pytest.approx(ref, rel=0.02)
    # and the outer scale matters here: Kolmogorov would be far larger
    assert zernike_covariance([2], d, r0)[0, 0] > 2 * c[0, 0]
