"""Runner phase screens against von Kármán theory, and frozen-flow bookkeeping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0, jv

from morfeo_calib.config import derived
from morfeo_calib.runner.grid import Grid2D
from morfeo_calib.runner.phase_screens import (
    FrozenFlowScreen,
    TurbulentLayer,
    atmosphere_layers,
    phase_screen,
    von_karman_psd,
    von_karman_structure_function,
    von_karman_variance,
)


def _integrate(f, scale: float) -> float:
    """∫_0^∞ f, split on log-spaced edges around the scale 1/``scale``."""
    edges = np.concatenate([[0.0], np.logspace(-5, 3, 400) / scale])
    return sum(quad(f, a, b, limit=200)[0] for a, b in zip(edges[:-1], edges[1:], strict=True))


def structure_function_from_psd(r: float, r0: float, L0: float) -> float:
    """D(r) = 4π ∫ f W(f) [1 − J0(2π f r)] df, numerically."""
    return _integrate(
        lambda f: 4 * math.pi * f * von_karman_psd(f, r0, L0) * (1 - j0(2 * math.pi * f * r)), r
    )


def ztilt_variance(diameter: float, r0: float, L0: float) -> float:
    """Variance [rad²] of the Noll-normalised Zernike tip (or tilt) over a disc."""
    R = 0.5 * diameter
    return _integrate(
        lambda f: (
            2
            * math.pi
            * f
            * von_karman_psd(f, r0, L0)
            * 2
            * (jv(2, 2 * math.pi * f * R) / (math.pi * f * R)) ** 2
        ),
        R,
    )


def test_closed_form_structure_function_matches_the_psd_integral():
    r0, L0 = 0.1, 25.0
    for r in (0.01, 0.1, 1.0, 5.0, 20.0):
        num = structure_function_from_psd(r, r0, L0)
        assert von_karman_structure_function(r, r0, L0) == pytest.approx(num, rel=1e-4)
    # Kolmogorov limit 6.8839 (r/r0)^(5/3) (approached as (r/L0)^(1/3): r/L0 = 1e-13
    # here, where the closed form would cancel catastrophically) and saturation at 2σ².
    for r in (1e-9, 1e-7):
        assert von_karman_structure_function(r, 1.0, 1e4) == pytest.approx(
            6.8839 * r ** (5 / 3), rel=1e-3
        )
    assert von_karman_structure_function(1e4, r0, L0) == pytest.approx(
        2 * von_karman_variance(r0, L0), rel=1e-6
    )
    assert 2 * von_karman_variance(1.0, 1.0) == pytest.approx(0.172629, rel=1e-5)


def test_noll_tilt_constant_in_the_kolmogorov_limit():
    # Noll (1976): the Z2 variance is 0.449 (D/r0)^(5/3).
    assert ztilt_variance(1.0, 1.0, 1e9) == pytest.approx(0.449, abs=2e-3)


def test_screen_structure_function_matches_von_karman():
    n, pixel, r0, L0 = 128, 0.04, 0.1, 25.0
    screens = phase_screen(n, pixel, r0, L0, np.random.default_rng(7), count=400)
    seps = np.array([2, 3, 4, 8, 16, 32, 48, n // 2])
    measured = np.array(
        [
            0.5
            * (
                np.mean((screens[:, :, s:] - screens[:, :, :-s]) ** 2)
                + np.mean((screens[:, s:, :] - screens[:, :-s, :]) ** 2)
            )
            for s in seps
        ]
    )
    theory = von_karman_structure_function(seps * pixel, r0, L0)
    # 2 px: the sampled screen has no power above Nyquist (≈ 2.5 % of D there).
    np.testing.assert_allclose(measured / theory, 1.0, atol=0.04)


def test_screen_tilt_variance_with_finite_outer_scale():
    n, pixel, r0, L0 = 64, 0.08, 0.1, 25.0
    diameter = 48 * pixel
    c = (np.arange(n) - 0.5 * (n - 1)) * pixel
    xx, yy = np.meshgrid(c, c)
    disc = np.hypot(xx, yy) <= 0.5 * diameter
    fit = np.linalg.pinv(np.column_stack([np.ones(disc.sum()), xx[disc], yy[disc]]))[1:]
    screens = phase_screen(n, pixel, r0, L0, np.random.default_rng(11), count=3000)
    # Plane slope b ↔ Noll tip coefficient a = b R / 2 (Z2 = 2 x / R).
    a = screens[:, disc] @ fit.T * (0.25 * diameter)
    theory = ztilt_variance(diameter, r0, L0)
    assert theory < 0.5 * ztilt_variance(diameter, r0, 1e9)  # L0 matters here
    assert np.mean(a**2) == pytest.approx(theory, rel=0.05)


def test_screens_are_deterministic_with_a_seed():
    a = phase_screen(64, 0.05, 0.15, 25.0, np.random.default_rng(3))
    b = phase_screen(64, 0.05, 0.15, 25.0, np.random.default_rng(3))
    c = phase_screen(64, 0.05, 0.15, 25.0, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_layers_at_true_distance_with_fractional_r0(mini_cfg):
    layers = atmosphere_layers(mini_cfg, 45.0)
    x = derived.airmass(mini_cfg, 45.0)
    atm = mini_cfg.atmosphere
    assert [ly.distance_m for ly in layers] == pytest.approx([h * x for h in atm.heights_m])
    r0 = derived.r0_los_m(mini_cfg, 45.0)
    assert sum(ly.r0_m ** (-5 / 3) for ly in layers) == pytest.approx(r0 ** (-5 / 3))
    ly = layers[2]  # 20 m/s towards 180°
    assert (ly.wind_x_m_s, ly.wind_y_m_s) == pytest.approx((-20.0, 0.0), abs=1e-12)


def _screen(vx: float, vy: float, duration: float = 0.1) -> FrozenFlowScreen:
    layer = TurbulentLayer(0.0, 0.0, 1.0, 0.2, vx, vy)
    window = Grid2D(-1.0, -0.5, 0.05, (21, 41))
    return FrozenFlowScreen(
        layer,
        window,
        duration,
        np.random.default_rng(5),
        outer_scale_m=25.0,
        wavelength_m=500e-9,
    )


@pytest.mark.parametrize(("vx", "vy"), [(10.0, 0.0), (-10.0, 0.0), (0.0, 10.0), (0.0, -10.0)])
def test_frozen_flow_translates_the_screen_with_the_wind(vx, vy):
    s = _screen(vx, vy)
    w0 = s.window_opd(0.0)
    w3 = s.window_opd(0.015)  # 10 m/s × 15 ms = 3 pixels of 5 cm
    # screen(x − v t): the pattern moves by +v t.
    if vx > 0:
        np.testing.assert_allclose(w3[:, 3:], w0[:, :-3], rtol=0, atol=1e-18)
    elif vx < 0:
        np.testing.assert_allclose(w3[:, :-3], w0[:, 3:], rtol=0, atol=1e-18)
    elif vy > 0:
        np.testing.assert_allclose(w3[3:], w0[:-3], rtol=0, atol=1e-18)
    else:
        np.testing.assert_allclose(w3[:-3], w0[3:], rtol=0, atol=1e-18)
    # Half a pixel: bilinear, the mean of the two neighbours.
    wh = s.window_opd(0.0025)
    if vx > 0:
        np.testing.assert_allclose(wh[:, 1:], 0.5 * (w0[:, 1:] + w0[:, :-1]), atol=1e-18)
    assert s.opd.shape[0] == s.opd.shape[1]


def test_frozen_flow_refuses_times_beyond_the_screen():
    s = _screen(10.0, 5.0, duration=0.05)
    s.window_opd(0.05)
    with pytest.raises(ValueError, match="duration_s"):
        s.window_opd(0.06)
    with pytest.raises(ValueError):
        s.window_opd(-0.01)


def test_screen_opd_scales_with_the_reference_wavelength():
    # 1 rad at 500 nm is 500/(2π) nm of OPD.
    s = _screen(0.0, 0.0)
    phase = phase_screen(s.n, 0.05, 0.2, 25.0, np.random.default_rng(5))
    np.testing.assert_allclose(s.opd, phase * 500e-9 / (2 * math.pi), rtol=1e-12, atol=0)


# ------------------------------------------------------------ extrusion (issue 20)


def _strip(vx: float, vy: float, seed: int, frames: int, l0: float) -> tuple[np.ndarray, int]:
    """The infinite screen [rad] a window's first column (vx) or row (vy) reads as the wind
    carries it by one pixel per frame: ``frames`` pixels long, the buffer's side wide."""
    layer = TurbulentLayer(0.0, 0.0, 1.0, 0.2, vx, vy)
    window = Grid2D(0.0, 0.0, 0.1, (28, 28))
    s = FrozenFlowScreen(
        layer, window, float(frames), np.random.default_rng(seed),
        outer_scale_m=l0, wavelength_m=2 * math.pi,
    )  # fmt: skip
    cols = [
        s.window_opd(float(k))[:, 0] if vx else s.window_opd(float(k))[0] for k in range(frames)
    ]
    return np.asarray(cols[::-1]).T, s.n  # (across, along): along in increasing position


@pytest.mark.parametrize(("vx", "vy"), [(0.1, 0.0), (0.0, -0.1)])
def test_extruded_screen_keeps_the_von_karman_structure_function(vx, vy):
    # A 28 × 28 window (32 px buffer) carried over 50 buffer lengths; L0 = 1.6 m: every
    # scale of the spectrum fits the stencil, so D must hold at all separations, along
    # the extrusion (far beyond the buffer) and across it. Independent truth: the closed
    # form (itself checked against the PSD integral above). 12 seeds: ~1 % noise.
    l0, r0, d = 1.6, 0.2, 0.1
    along = {lag: [] for lag in (1, 2, 4, 8, 16, 32, 64, 128)}
    across = {lag: [] for lag in (1, 2, 4, 8, 14)}
    for seed in range(12):
        strip, n = _strip(vx, vy, seed, 1600, l0)
        strip = strip[:, 2 * n :]  # what the initial FFT buffer held: not extruded
        for lag, v in along.items():
            v.append(np.mean((strip[:, lag:] - strip[:, :-lag]) ** 2))
        for lag, v in across.items():
            v.append(np.mean((strip[lag:] - strip[:-lag]) ** 2))
    for table in (along, across):
        for lag, v in table.items():
            ratio = float(np.mean(v)) / float(von_karman_structure_function(lag * d, r0, l0))
            assert ratio == pytest.approx(1.0, abs=0.03), (lag, ratio, table is along)


def test_extruded_screen_with_a_large_outer_scale_within_its_buffer():
    # L0 = 8 buffer sides (the runner's regime or worse): D holds within the buffer; the
    # stencil's finite memory only shows beyond it (module docstring).
    l0, r0, d = 25.6, 0.2, 0.1
    along = {lag: [] for lag in (1, 4, 8, 16)}
    for seed in range(12):
        strip, n = _strip(0.1, 0.0, seed, 1600, l0)
        strip = strip[:, 2 * n :]
        for lag, v in along.items():
            v.append(np.mean((strip[:, lag:] - strip[:, :-lag]) ** 2))
    for lag, v in along.items():
        ratio = float(np.mean(v)) / float(von_karman_structure_function(lag * d, r0, l0))
        assert ratio == pytest.approx(1.0, abs=0.04), (lag, ratio)


def test_extruded_screen_is_a_function_of_time_alone():
    # Diagonal wind: columns and rows extruded in one canonical order whatever the reads.
    times = np.linspace(0.0, 0.6, 31)  # 10 m/s × 0.6 s = 120 px ≫ the 44 px buffer
    a = _screen(10.0, -7.0, duration=0.6)
    step_by_step = [a.window_opd(t) for t in times]
    b = _screen(10.0, -7.0, duration=0.6)
    for t, w in zip(times[::-1], step_by_step[::-1], strict=True):  # backwards: rewinds
        np.testing.assert_array_equal(b.window_opd(t), w)
    c = _screen(10.0, -7.0, duration=0.6)
    np.testing.assert_array_equal(c.window_opd(0.6), step_by_step[-1])  # one jump


def test_extruded_screen_translates_exactly_across_buffers():
    s = _screen(10.0, 10.0, duration=1.0)  # 200 px along each axis, buffer 44 px
    for t in (0.0, 0.3, 0.7):
        w0, w3 = s.window_opd(t), s.window_opd(t + 0.015)  # 3 px along x and y
        np.testing.assert_allclose(w3[3:, 3:], w0[:-3, :-3], rtol=0, atol=1e-18)
