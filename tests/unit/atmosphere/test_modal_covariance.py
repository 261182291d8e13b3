"""Von Kármán modal covariances: structure, scalings and the FFT route for sampled modes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.atmosphere.modal_covariance import (
    VON_KARMAN_CONSTANT,
    analysis_functions,
    noll_nm,
    piston_removed_variance,
    sampled_mode_covariance,
    von_karman_psd,
    zernike_covariance,
)


def _zernike(j: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Noll-normalised Zernike on the unit disc (independent of the module under test)."""
    n, m = noll_nm(j)
    r, t = np.hypot(x, y), np.arctan2(y, x)
    rad = sum(
        (-1) ** k
        * math.factorial(n - k)
        / (math.factorial(k) * math.factorial((n + m) // 2 - k) * math.factorial((n - m) // 2 - k))
        * r ** (n - 2 * k)
        for k in range((n - m) // 2 + 1)
    )
    if m == 0:
        return math.sqrt(n + 1) * rad
    ang = np.cos(m * t) if j % 2 == 0 else np.sin(m * t)
    return math.sqrt(2 * (n + 1)) * rad * ang


def test_noll_indices():
    expect = [(0, 0), (1, 1), (1, 1), (2, 0), (2, 2), (2, 2), (3, 1), (3, 1), (3, 3), (3, 3)]
    assert [noll_nm(j) for j in range(1, 11)] == expect
    assert noll_nm(11) == (4, 0) and noll_nm(22) == (6, 0)
    with pytest.raises(ValueError):
        noll_nm(0)


def test_psd_constant_and_outer_scale():
    assert VON_KARMAN_CONSTANT == pytest.approx(0.0229, abs=1e-4)
    k = np.array([0.01, 0.1, 1.0])
    kol = von_karman_psd(k, 0.1)
    np.testing.assert_allclose(kol, VON_KARMAN_CONSTANT * 0.1 ** (-5 / 3) * k ** (-11 / 3))
    assert np.all(von_karman_psd(k, 0.1, 25.0) < kol)
    assert von_karman_psd(0.0, 0.1, 25.0) == pytest.approx(
        VON_KARMAN_CONSTANT * 0.1 ** (-5 / 3) * 25.0 ** (11 / 3)
    )


def test_structure_and_known_cross_covariance():
    js = list(range(2, 23))
    c = zernike_covariance(js, 8.0, 0.1)
    np.testing.assert_allclose(c, c.T, atol=0)
    assert np.linalg.eigvalsh(c).min() > 0
    scale = (8.0 / 0.1) ** (5 / 3)
    # Noll 1976: <a2 a8> = <a3 a7> = −0.0141 (D/r0)^(5/3), <a2²> = 0.449 (D/r0)^(5/3)
    assert c[0, 6] / scale == pytest.approx(-0.0141, rel=0.01)
    assert c[1, 5] == pytest.approx(c[0, 6])
    assert c[0, 0] / scale == pytest.approx(0.449, rel=0.005)
    # different azimuthal order or parity: uncorrelated
    assert c[0, 1] == 0.0 and c[0, 2] == 0.0 and c[3, 4] == 0.0 and c[0, 5] == 0.0


def test_scalings_fraction_wavelength_and_outer_scale():
    js = [2, 3, 4, 7, 11]
    ref = zernike_covariance(js, 38.5, 0.15, 25.0)
    f = 0.3
    np.testing.assert_allclose(
        zernike_covariance(js, 38.5, 0.15, 25.0, fraction=f),
        zernike_covariance(js, 38.5, 0.15 * f**-0.6, 25.0),
        rtol=1e-12,
    )
    lam = 500e-9
    np.testing.assert_allclose(
        zernike_covariance(js, 38.5, 0.15, 25.0, r0_wavelength_m=lam),
        ref * (lam / (2 * math.pi)) ** 2,
        rtol=1e-14,
    )
    kol = zernike_covariance(js, 8.0, 0.1)
    np.testing.assert_allclose(zernike_covariance(js, 16.0, 0.1), kol * 2 ** (5 / 3), rtol=1e-9)
    # a finite outer scale reduces tip-tilt most; a huge one tends to Kolmogorov (tilt
    # converges slowly, as (D/L0)^(1/3))
    vk = zernike_covariance(js, 8.0, 0.1, 25.0)
    assert vk[0, 0] < 0.9 * kol[0, 0]
    np.testing.assert_allclose(
        np.diag(zernike_covariance(js, 8.0, 0.1, 1e9)), np.diag(kol), rtol=5e-3
    )
    with pytest.raises(ValueError):
        zernike_covariance([1, 2], 8.0, 0.1)
    assert zernike_covariance([1], 8.0, 0.1, 25.0)[0, 0] > 0


def test_piston_removed_variance_outer_scale():
    kol = piston_removed_variance(8.0, 0.1)
    assert kol / (80.0 ** (5 / 3)) == pytest.approx(1.0324, rel=1e-3)
    assert piston_removed_variance(8.0, 0.1, 25.0) < kol


def test_analysis_functions_recover_coefficients():
    rng = np.random.default_rng(0)
    n = 24
    c = (np.arange(n) - (n - 1) / 2) / (n / 2)
    x, y = np.meshgrid(c, c)
    mask = (np.hypot(x, y) <= 1).astype(float)
    modes = np.array([_zernike(j, x, y) * mask for j in range(2, 12)])
    a = rng.standard_normal(len(modes))
    phase = np.tensordot(a, modes, axes=1)
    q = analysis_functions(modes, mask)
    np.testing.assert_allclose(np.tensordot(q, phase, axes=2), a, rtol=1e-10, atol=1e-12)


def test_fft_route_matches_analytic_zernike():
    d, r0, l0, npix = 38.5, 0.15, 25.0, 64
    dx = d / npix
    c = (np.arange(npix) - (npix - 1) / 2) * dx
    x, y = np.meshgrid(c, c)
    mask = (np.hypot(x, y) <= d / 2).astype(float)
    js = list(range(2, 16))
    modes = np.array([_zernike(j, x / (d / 2), y / (d / 2)) * mask for j in js])
    cs = sampled_mode_covariance(modes, dx, r0, l0, weights=mask, padding=2)
    ca = zernike_covariance(js, d, r0, l0)
    np.testing.assert_allclose(np.diag(cs), np.diag(ca), rtol=0.025)
    assert np.abs(cs - ca).max() < 0.01 * np.abs(ca).max()
    # truncating k to well beyond the modes' bandwidth changes nothing measurable
    ck = sampled_mode_covariance(modes, dx, r0, l0, weights=mask, padding=2, k_max=0.5 / dx)
    np.testing.assert_allclose(np.diag(ck), np.diag(cs), rtol=2e-3)
