"""Slope-noise covariance: photometry, CoG noise, LGS elongation blocks, ordering."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.sensors.noise import (
    FWHM_TO_SIGMA,
    SlopeNoise,
    StackedNoise,
    cog_noise_variance,
    elongation,
    lgs_slope_noise,
    ngs_photons,
    noise_covariance,
    wfs_slope_noise,
    zero_point_photons,
)
from morfeo_calib.units import ARCSEC


def test_zero_points_follow_the_documented_table():
    # V: 3640 Jy × Δλ/λ 0.16 / h ≈ 8.8e9 photons/s/m² (≈ 1000 photons/s/cm²/Å × 880 Å)
    assert zero_point_photons("V") == pytest.approx(3640e-26 * 0.16 / 6.62607015e-34)
    assert zero_point_photons("V") == pytest.approx(8.8e9, rel=0.01)
    assert zero_point_photons("H") == pytest.approx(1080e-26 * 0.23 / 6.62607015e-34)
    with pytest.raises(ValueError):
        zero_point_photons("Na")
    n0 = ngs_photons(10.0, "R", 2.0, 0.01, 0.5)
    assert ngs_photons(15.0, "R", 2.0, 0.01, 0.5) == pytest.approx(n0 / 100.0)
    assert n0 == pytest.approx(zero_point_photons("R") * 1e-4 * 2.0 * 0.5 * 0.01)


def test_cog_variances_match_brute_force_and_monte_carlo():
    n_ph, fwhm, pix, nw, ron = 200.0, 1.2 * ARCSEC, 0.5 * ARCSEC, 6, 2.0
    ph, rd = cog_noise_variance(n_ph, fwhm, pix, nw, ron)
    assert ph == pytest.approx((fwhm * FWHM_TO_SIGMA) ** 2 / n_ph)
    xs = (np.arange(nw) - (nw - 1) / 2) * pix
    xx, _ = np.meshgrid(xs, xs)
    assert rd == pytest.approx(np.sum(xx**2) * ron**2 / n_ph**2, rel=1e-12)
    # photon noise of an untruncated Gaussian spot: the CoG of N photon arrivals
    rng = np.random.default_rng(1)
    sig = fwhm * FWHM_TO_SIGMA
    cogs = rng.normal(0.0, sig, size=(20000, int(n_ph))).mean(axis=1)
    assert np.var(cogs) == pytest.approx(ph, rel=0.03)
    with pytest.raises(ValueError):
        cog_noise_variance(0.0, fwhm, pix, nw, ron)


def test_elongation_geometry():
    centres = np.array([[10.0, 0.0], [0.0, -5.0], [3.0, 4.0]])
    length, angle = elongation(centres, (0.0, 0.0), 1e5, 1e4)
    np.testing.assert_allclose(length, 1e4 * np.array([10.0, 5.0, 5.0]) / 1e10)
    np.testing.assert_allclose(angle, [0.0, -np.pi / 2, np.arctan2(4, 3)])


def test_lgs_blocks_are_rotated_along_and_across():
    centres = np.array([[20.0, 0.0], [0.0, 0.0], [-14.0, 14.0], [0.0, 30.0]])
    launch = (0.0, 0.0)
    rng, dh, nph, fwhm, pix, nw, ron = 1.0e5, 1.2e4, 500.0, 1.0 * ARCSEC, 1.15 * ARCSEC, 8, 1.0
    n = lgs_slope_noise(centres, launch, rng, dh, nph, fwhm, pix, nw, ron)
    length, angle = elongation(centres, launch, rng, dh)
    _, rd = cog_noise_variance(nph, fwhm, pix, nw, ron)
    for i, b in enumerate(n.blocks()):
        w, v = np.linalg.eigh(b)
        ph_across = (fwhm * FWHM_TO_SIGMA) ** 2 / nph
        ph_along = (fwhm**2 + length[i] ** 2) * FWHM_TO_SIGMA**2 / nph
        np.testing.assert_allclose(sorted(w), sorted([ph_along + rd, ph_across + rd]), rtol=1e-12)
        if length[i] > 0:
            direction = np.array([math.cos(angle[i]), math.sin(angle[i])])
            assert abs(v[:, np.argmax(w)] @ direction) == pytest.approx(1.0, abs=1e-10)
    # at the launch point there is no elongation: isotropic, uncorrelated
    assert n.xx[1] == pytest.approx(n.yy[1]) and n.xy[1] == pytest.approx(0.0, abs=1e-30)
    # diagonal subaperture: strongly correlated x/y
    assert n.xy[2] < 0 and abs(n.xy[2]) > 0.3 * n.xx[2]


def test_sparse_layout_inverse_and_whitening():
    rng = np.random.default_rng(2)
    k = 7
    xx, yy = 1 + rng.random(k), 1 + rng.random(k)
    xy = 0.5 * np.sqrt(xx * yy) * rng.uniform(-1, 1, k)
    n = SlopeNoise(xx, yy, xy)
    c = n.to_sparse().toarray()
    assert c.shape == (2 * k, 2 * k)
    np.testing.assert_allclose(np.diag(c), np.concatenate([xx, yy]))
    np.testing.assert_allclose(np.diag(c, k), xy)
    np.testing.assert_allclose(n.inverse().to_sparse().toarray() @ c, np.eye(2 * k), atol=1e-12)
    st = StackedNoise([n, SlopeNoise(xx[:3], yy[:3], 0 * xx[:3])])
    assert st.n_slopes == 2 * k + 6
    w = st.whiten_rows_(np.eye(st.n_slopes))
    np.testing.assert_allclose(w.T @ w, st.inverse_sparse().toarray(), atol=1e-12)
    np.testing.assert_allclose(st.whiten_cols_(np.eye(st.n_slopes)), w, atol=1e-15)
    a = rng.standard_normal((st.n_slopes, 4))
    np.testing.assert_allclose(st.apply_inverse(a), st.inverse_sparse() @ a, atol=1e-12)
    with pytest.raises(ValueError):
        SlopeNoise([1.0], [1.0], [2.0])


def test_configured_wfs(mini_cfg):
    from morfeo_calib.config import derived

    lgs = [w for w in mini_cfg.wfs if w.kind == "lgs"]
    st = noise_covariance(mini_cfg, "lgs")
    assert st.n_slopes == sum(derived.n_slopes(mini_cfg, w) for w in lgs)
    n1 = st.parts[0]
    assert np.any(np.abs(n1.xy) > 0)
    # further from the launch point: more elongation, more noise along it
    grid = derived.lenslet_grid(mini_cfg, lgs[0])
    xx, yy = grid.centres()
    valid = derived.valid_subaperture_map(mini_cfg, lgs[0])
    lx, ly = derived.launch_positions_m(mini_cfg)[0]
    r = np.hypot(xx[valid] - lx, yy[valid] - ly)
    big = np.linalg.eigvalsh(n1.blocks()).max(axis=1)
    assert big[np.argmax(r)] > big[np.argmin(r)]
    lo = next(w for w in mini_cfg.wfs if w.kind == "lo")
    nlo = wfs_slope_noise(mini_cfg, lo)
    assert nlo.n_subap == derived.n_valid_subapertures(mini_cfg, lo)
    assert np.all(nlo.xy == 0) and np.allclose(nlo.xx, nlo.yy)
