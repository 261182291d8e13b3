"""The runner's Shack-Hartmann model: slopes from analytic phases, noise, LGS effects."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.runner.sh_model import ShackHartmannWFS, subaperture_sampling
from morfeo_calib.runner.sh_noise import (
    PHOTOMETRIC_BANDS,
    cog_photon_noise_variance,
    cog_read_noise_variance,
    default_spot_fwhm,
    ngs_photon_rate,
    wfs_noise_model,
    zero_point_photon_rate,
)
from morfeo_calib.units import ARCSEC

SPACING = 0.05  # the mini runner pixel (8 m / (2 × 80))


@pytest.fixture(scope="module")
def samplings(mini_cfg):
    return {
        frame: [subaperture_sampling(mini_cfg, w, SPACING, frame) for w in mini_cfg.wfs]
        for frame in ("lenslet", "pupil")
    }


def test_sampling_follows_the_valid_map_and_lenslet_order(mini_cfg, samplings):
    for w, s in zip(mini_cfg.wfs, samplings["lenslet"], strict=True):
        assert s.n_valid == derived.n_valid_subapertures(mini_cfg, w)
        assert s.n_slopes == derived.n_slopes(mini_cfg, w)
        assert s.gradient.shape == (s.n_slopes, s.x.size)
        grid = derived.lenslet_grid(mini_cfg, w)
        cx, cy = grid.centres()
        valid = derived.valid_subaperture_map(mini_cfg, w)
        full = s.illuminated_fraction == 1.0
        # Fully illuminated subapertures: their centre is the lenslet centre, row-major.
        np.testing.assert_allclose(s.centre_x[full], cx[valid][full], atol=1e-12)
        np.testing.assert_allclose(s.centre_y[full], cy[valid][full], atol=1e-12)
    lgs = samplings["lenslet"][0]
    assert lgs.samples_per_subap == 16 and lgs.spacing_m == pytest.approx(SPACING)


@pytest.mark.parametrize("frame", ["lenslet", "pupil"])
def test_pure_tilt_gives_uniform_slopes(mini_cfg, samplings, frame):
    ax, ay = 2.0e-6, -0.7e-6  # OPD = ax x + ay y (pupil frame)
    for s in samplings[frame]:
        sl = s.slopes(ax * s.x + ay * s.y)
        ex, ey = s.to_slope_frame(ax, ay)
        n = s.n_valid
        np.testing.assert_allclose(sl[:n], ex, rtol=0, atol=1e-18)
        np.testing.assert_allclose(sl[n:], ey, rtol=0, atol=1e-18)
    # The lenslet frame turns with the lenslets (LGSWFS2: 14.2°).
    s = samplings["lenslet"][1]
    rho = math.radians(14.2)
    sl = s.slopes(ax * s.x + ay * s.y)
    assert sl[0] == pytest.approx(ax * math.cos(rho) + ay * math.sin(rho), rel=1e-12)
    assert sl[-1] == pytest.approx(-ax * math.sin(rho) + ay * math.cos(rho), rel=1e-12)


@pytest.mark.parametrize("frame", ["lenslet", "pupil"])
def test_focus_gives_slopes_linear_in_position(samplings, frame):
    kappa = 3.0e-7  # OPD = κ r²/2: gradient κ (x, y)
    for s in samplings[frame]:
        sl = s.slopes(0.5 * kappa * (s.x**2 + s.y**2))
        n = s.n_valid
        full = s.illuminated_fraction == 1.0
        # Exact where the subaperture is fully lit (pair midpoints average to the centre).
        np.testing.assert_allclose(sl[:n][full], kappa * s.centre_sx[full], atol=1e-18)
        np.testing.assert_allclose(sl[n:][full], kappa * s.centre_sy[full], atol=1e-18)
        # Everywhere, to the pair-midpoint vs area-centre difference (≲ half a sample).
        tol = kappa * s.spacing_m
        np.testing.assert_allclose(sl[:n], kappa * s.centre_sx, atol=tol)
        np.testing.assert_allclose(sl[n:], kappa * s.centre_sy, atol=tol)
        if n > 1:  # the fitted coefficient
            c = np.concatenate([s.centre_sx, s.centre_sy])
            assert np.dot(c, sl) / np.dot(c, c) == pytest.approx(kappa, rel=5e-3)
        else:  # a full-aperture sensor sees no focus
            assert np.abs(sl).max() < 1e-12 * kappa


def test_photometric_zero_points():
    # V: f_λ Δλ λ / hc = 3.631e-2 W m⁻² m⁻¹ × 88 nm × 545 nm / hc ≈ 8.77e9 ph s⁻¹ m⁻².
    assert zero_point_photon_rate("V") == pytest.approx(8.77e9, rel=5e-3)
    assert zero_point_photon_rate("H") == pytest.approx(2.87e9, rel=5e-3)
    assert ngs_photon_rate(5.0, "R") == pytest.approx(zero_point_photon_rate("R") * 1e-2)
    assert set(PHOTOMETRIC_BANDS) == {"V", "R", "I", "J", "H", "K"}
    with pytest.raises(ValueError, match="Na"):
        zero_point_photon_rate("Na")


def test_noise_variance_formulas():
    # Gaussian spot: σ² = FWHM²/(8 ln2 N); CoG read noise over 4 × 3 px of 1″, σ_e = 2 e⁻.
    assert cog_photon_noise_variance(1.0, 100.0) == pytest.approx(1 / (800 * math.log(2)))
    # Σ x² over 3 rows of pixel centres −1.5, −0.5, 0.5, 1.5 = 3 × 5 = 15 px².
    assert cog_read_noise_variance(2.0, 1.0, 4, 3, 10.0) == pytest.approx(4 * 15 / 100)


def test_ngs_noise_model_photons_and_variance(mini_cfg, samplings):
    w = mini_cfg.wfs[9]  # REFWFS1 on NGS1, R = 16.8, 100 Hz
    s = samplings["lenslet"][9]
    nm = wfs_noise_model(mini_cfg, w, s)
    n_ph = ngs_photon_rate(16.8, "R") * (2.0**2 * s.illuminated_fraction) * 0.01 * w.throughput
    np.testing.assert_allclose(nm.n_photons, n_ph, rtol=1e-12)
    fwhm = 750e-9 / 2.0  # λ/d: NGS spots diffraction-limited per subaperture
    assert default_spot_fwhm(mini_cfg, w) == pytest.approx(fwhm)
    p = w.pixel_scale_arcsec * ARCSEC
    nw = max(2, math.ceil(2 * fwhm / p))
    var = cog_photon_noise_variance(fwhm, n_ph) + cog_read_noise_variance(
        w.read_noise_e, p, nw, nw, n_ph
    )
    np.testing.assert_allclose(nm.variance(), np.concatenate([var, var]), rtol=1e-12)
    np.testing.assert_allclose(nm.covariance[:, 0, 1], 0.0, atol=0)
    # A longer integration collects proportionally more photons.
    nm2 = wfs_noise_model(mini_cfg, w, s, integration_time_s=0.02)
    np.testing.assert_allclose(nm2.n_photons, 2 * nm.n_photons)


def test_lgs_elongation_raises_noise_along_the_launch_direction(mini_cfg, samplings):
    w = mini_cfg.wfs[0]  # LGS1 at PA 30°, launched from PA 30° at 5 m
    for frame in ("lenslet", "pupil"):
        s = samplings[frame][0]
        nm = wfs_noise_model(mini_cfg, w, s)
        launch = derived.launch_positions_m(mini_cfg)[0]
        d = np.column_stack([s.centre_x - launch[0], s.centre_y - launch[1]])
        b = np.hypot(d[:, 0], d[:, 1])
        ux, uy = s.to_slope_frame(d[:, 0] / b, d[:, 1] / b)
        along = (
            ux * ux * nm.covariance[:, 0, 0]
            + 2 * ux * uy * nm.covariance[:, 0, 1]
            + uy * uy * nm.covariance[:, 1, 1]
        )
        across = (
            uy * uy * nm.covariance[:, 0, 0]
            - 2 * ux * uy * nm.covariance[:, 0, 1]
            + ux * ux * nm.covariance[:, 1, 1]
        )
        far = int(np.argmax(b))
        near = int(np.argmin(b))
        assert along[far] > 2.0 * across[far]  # elongated spot: noisier along
        assert along[far] > along[near]
        # The documented formulas: ε = b ΔH/(H² − ΔH²/4) along, FWHM₀ across.
        H = derived.lgs_range_m(mini_cfg)
        dH = mini_cfg.lgs.sodium_thickness_m * derived.airmass(mini_cfg)
        eps = b * dH / (H**2 - dH**2 / 4)
        f0 = default_spot_fwhm(mini_cfg, w)
        f_al = np.hypot(f0, eps)
        p = w.pixel_scale_arcsec * ARCSEC
        n_al = np.clip(np.ceil(2 * f_al / p), 2, 14)
        n_ac = max(2, math.ceil(2 * f0 / p))
        n_ph = nm.n_photons
        ron = w.read_noise_e
        np.testing.assert_allclose(
            along,
            cog_photon_noise_variance(f_al, n_ph)
            + cog_read_noise_variance(ron, p, n_al, n_ac, n_ph),
            rtol=1e-10,
        )
        np.testing.assert_allclose(
            across,
            cog_photon_noise_variance(f0, n_ph) + cog_read_noise_variance(ron, p, n_ac, n_al, n_ph),
            rtol=1e-10,
        )
        assert cog_photon_noise_variance(f_al[far], n_ph[far]) > 0.8 * along[far]


def test_noise_realisations_match_the_model(mini_cfg, samplings):
    w = mini_cfg.wfs[0]
    s = samplings["lenslet"][0]
    nm = wfs_noise_model(mini_cfg, w, s)
    rng = np.random.default_rng(2024)
    draws = np.array([nm.sample(rng) for _ in range(20000)])
    n = s.n_valid
    np.testing.assert_allclose(draws.var(axis=0) / nm.variance(), 1.0, atol=0.05)
    assert np.mean(draws.var(axis=0) / nm.variance()) == pytest.approx(1.0, abs=0.01)
    cov_xy = np.mean(draws[:, :n] * draws[:, n:], axis=0)
    scale = np.sqrt(nm.covariance[:, 0, 0] * nm.covariance[:, 1, 1])
    np.testing.assert_allclose(cov_xy / scale, nm.covariance[:, 0, 1] / scale, atol=0.04)
    assert np.abs(draws.mean(axis=0)).max() < 0.05 * np.sqrt(nm.variance()).max()


def _sensor(mini_cfg, samplings, k: int) -> ShackHartmannWFS:
    w = mini_cfg.wfs[k]
    s = samplings["lenslet"][k]
    return ShackHartmannWFS(
        w,
        s,
        wfs_noise_model(mini_cfg, w, s),
        lgs_range_m=derived.lgs_range_m(mini_cfg) if w.kind == "lgs" else None,
        airmass=derived.airmass(mini_cfg),
    )


def test_inhibited_wfs_reads_zeros(mini_cfg, samplings):
    wfs = _sensor(mini_cfg, samplings, 0)
    geo = np.full(wfs.n_slopes, 1e-6)
    rng = np.random.default_rng(0)
    assert np.any(wfs.read(geo, rng) != geo)
    wfs.inhibited = True
    np.testing.assert_array_equal(wfs.read(geo, rng), np.zeros(wfs.n_slopes))
    wfs.set_sodium_altitude_error(100.0)
    np.testing.assert_array_equal(wfs.read(geo, rng), np.zeros(wfs.n_slopes))


def test_sodium_altitude_error_gives_a_pure_focus_of_the_right_amplitude(mini_cfg, samplings):
    wfs = _sensor(mini_cfg, samplings, 2)
    s = wfs.sampling
    H = derived.lgs_range_m(mini_cfg)
    X = derived.airmass(mini_cfg)
    dh = 50.0  # m, vertical
    wfs.set_sodium_altitude_error(dh)
    assert wfs.sodium_range_error_m == pytest.approx(dh * X)
    geo = np.zeros(wfs.n_slopes)
    out = wfs.read(geo, None, noise=False)
    # ΔOPD = −δH r²/(2H²): slopes −(δH/H²) × subaperture centre.
    k = -dh * X / H**2
    n = s.n_valid
    full = s.illuminated_fraction == 1.0
    np.testing.assert_allclose(out[:n][full], k * s.centre_sx[full], rtol=1e-12, atol=0)
    np.testing.assert_allclose(out[n:][full], k * s.centre_sy[full], rtol=1e-12, atol=0)
    c = np.concatenate([s.centre_sx, s.centre_sy])
    assert np.dot(c, out) / np.dot(c, c) == pytest.approx(k, rel=5e-3)
    # The same as measuring the spherical-wave OPD difference exactly.
    r2 = s.x**2 + s.y**2
    h1 = H + dh * X
    exact = r2 / (np.sqrt(h1**2 + r2) + h1) - r2 / (np.sqrt(H**2 + r2) + H)  # √(H²+r²) − H
    np.testing.assert_allclose(out, s.slopes(exact), rtol=2e-3, atol=1e-6 * abs(k))
    # An NGS sensor has no sodium focus.
    with pytest.raises(ValueError):
        _sensor(mini_cfg, samplings, 9).set_sodium_altitude_error(1.0)


def test_noise_needs_a_generator(mini_cfg, samplings):
    wfs = _sensor(mini_cfg, samplings, 6)
    with pytest.raises(ValueError, match="generator"):
        wfs.read(np.zeros(wfs.n_slopes), None)
