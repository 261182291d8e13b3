"""Runner propagation: LGS cones and footprint shifts on layers, DMs with true placement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import (
    AffineMap,
    DMGridSampler,
    GaussianDM,
    Misregistration,
    pupil_to_plane,
)

SHIFT = Misregistration(shift_x_m=0.13, shift_y_m=-0.07)


@pytest.fixture(scope="module")
def model(mini_cfg):
    opts = RunnerOptions(
        noise=False,
        duration_s=0.01,
        dm_misregistration={"DM2": Misregistration(rotation_rad=0.01, magnification=0.002)},
        wfs_dm_misregistration={("LGSWFS1", "M4"): SHIFT},
    )
    return PhysicalModel(mini_cfg, seed=3, options=opts)


def _layer_opd(model, k, fn):
    out = [np.zeros(s.grid.size) for s in model.screens]
    xx, yy = model.screens[k].grid.coordinates()
    out[k] = fn(xx, yy).ravel()
    return out


def test_pupil_to_plane_cone_and_shift():
    x, y = pupil_to_plane(np.array([4.0]), np.array([-2.0]), 1e-4, 2e-4, 100e3, 10e3)
    assert (x[0], y[0]) == pytest.approx((4.0 * 0.9 + 1.0, -2.0 * 0.9 + 2.0))
    x, y = pupil_to_plane(np.array([4.0]), np.array([-2.0]), 1e-4, 2e-4, math.inf, 10e3)
    assert (x[0], y[0]) == pytest.approx((5.0, 0.0))


def test_layer_tilt_seen_through_the_lgs_cone(mini_cfg, model):
    # OPD α x on a layer at distance h: the LGS sees α (x_p (1 − h/H) + θx h), slope α (1 − h/H).
    H = derived.lgs_range_m(mini_cfg)
    alpha = 1.5e-6
    for k, screen in enumerate(model.screens):
        h = screen.layer.distance_m
        s = model.geometric_slopes(0.0, None, _layer_opd(model, k, lambda x, y: alpha * x))
        for w in model.wfs:
            sl = s[model.slope_slices[w.name]]
            scale = 1.0 - h / H if w.kind == "lgs" else 1.0
            ex, ey = w.sampling.to_slope_frame(alpha * scale, 0.0)
            n = w.sampling.n_valid
            np.testing.assert_allclose(sl[:n], ex, rtol=1e-12, atol=1e-20)
            np.testing.assert_allclose(sl[n:], ey, rtol=1e-12, atol=1e-20)
    assert model.screens[-1].layer.distance_m > 18e3  # 16 km × airmass at 30°


def test_bilinear_layer_phase_shows_cone_compression_and_footprint_shift(mini_cfg, model):
    # OPD β x y is reproduced exactly by bilinear interpolation. Through
    # x = k x_p + θx h, y = k y_p + θy h its pupil gradient is β k (k y_p + θy h, k x_p + θx h).
    beta = 2e-7
    H = derived.lgs_range_m(mini_cfg)
    srcs = derived.sources(mini_cfg)
    k_layer = 2
    h = model.screens[k_layer].layer.distance_m
    s = model.geometric_slopes(0.0, None, _layer_opd(model, k_layer, lambda x, y: beta * x * y))
    for w, cfg_w in zip(model.wfs, mini_cfg.wfs, strict=True):
        src = srcs[cfg_w.source]
        k = 1.0 - h / H if w.kind == "lgs" else 1.0
        smp = w.sampling
        gx = beta * k * (k * smp.centre_y + src.theta_y * h)
        gy = beta * k * (k * smp.centre_x + src.theta_x * h)
        ex, ey = smp.to_slope_frame(gx, gy)
        sl = s[model.slope_slices[w.name]]
        n = smp.n_valid
        full = smp.illuminated_fraction == 1.0
        np.testing.assert_allclose(sl[:n][full], ex[full], rtol=1e-9, atol=1e-20)
        np.testing.assert_allclose(sl[n:][full], ey[full], rtol=1e-9, atol=1e-20)
        assert np.abs(src.theta_y * h * beta) > 0.1 * np.abs(gx).max()  # the shift shows


def test_influence_function_coupling_and_shift():
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])
    dm = GaussianDM("T", 1000.0, 0.5, 0.3, pos)
    assert dm.surface(np.array([0.5]), np.array([0.0]), np.array([1.0, 0, 0]))[0] == (
        pytest.approx(0.3)
    )
    shifted = dm.with_placement(SHIFT.affine())
    rng = np.random.default_rng(0)
    x, y, c = rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.standard_normal(3)
    # A DM shifted by s shows at q what the nominal DM shows at q − s.
    np.testing.assert_allclose(
        shifted.surface(x, y, c), dm.surface(x - 0.13, y + 0.07, c), rtol=1e-13, atol=1e-15
    )


def test_misregistration_affine_maps():
    m = Misregistration(
        shift_x_m=0.1,
        shift_y_m=0.2,
        rotation_rad=0.3,
        magnification=0.01,
        anamorphosis_0=0.002,
        anamorphosis_45=-0.001,
    ).affine()
    p = (np.array([1.0, -2.0]), np.array([0.5, 3.0]))
    np.testing.assert_allclose(m.inverse_apply(*m.apply(*p)), p, atol=1e-14)
    rot = Misregistration(rotation_rad=math.pi / 2).affine()
    assert rot.apply(1.0, 0.0) == pytest.approx((0.0, 1.0))  # +x towards +y
    mag = Misregistration(magnification=0.1).affine()
    assert mag.apply(2.0, -1.0) == pytest.approx((2.2, -1.1))
    both = m.then(rot)
    np.testing.assert_allclose(both.apply(*p), rot.apply(*m.apply(*p)), atol=1e-14)
    assert AffineMap().is_identity and not m.is_identity


def test_wfs_sees_the_dm_at_its_true_placement(mini_cfg, model):
    rng = np.random.default_rng(1)
    c = np.zeros(model.n_commands)
    sl_m4 = model.command_slices["M4"]
    c[sl_m4] = rng.standard_normal(sl_m4.stop - sl_m4.start) * 1e-7
    s = model.geometric_slopes(0.0, c, [np.zeros(sc.grid.size) for sc in model.screens])
    m4 = next(d for d in model.dms if d.name == "M4")
    srcs = derived.sources(mini_cfg)
    for w, cfg_w in zip(model.wfs, mini_cfg.wfs, strict=True):
        src = srcs[cfg_w.source]
        smp = w.sampling
        px, py = pupil_to_plane(smp.x, smp.y, src.theta_x, src.theta_y, src.range_m, 600.0)
        shift = (0.13, -0.07) if w.name == "LGSWFS1" else (0.0, 0.0)
        expect = smp.slopes(m4.surface(px - shift[0], py - shift[1], c[sl_m4]))
        np.testing.assert_allclose(
            s[model.slope_slices[w.name]], expect, rtol=1e-10, atol=1e-12 * np.abs(expect).max()
        )
    # The shift matters: LGSWFS1 and a nominal evaluation differ.
    smp = model.wfs[0].sampling
    src = srcs["LGS1"]
    px, py = pupil_to_plane(smp.x, smp.y, src.theta_x, src.theta_y, src.range_m, 600.0)
    nominal = smp.slopes(m4.surface(px, py, c[sl_m4]))
    assert np.abs(s[model.slope_slices["LGSWFS1"]] - nominal).max() > 0.05 * np.abs(nominal).max()


def test_dm_rotation_and_magnification_reach_the_science_path(mini_cfg, model):
    # Science OPD of DM2 (rotated, magnified) from the grid sampler vs the exact surface.
    rng = np.random.default_rng(2)
    c = np.zeros(model.n_commands)
    sl = model.command_slices["DM2"]
    c[sl] = rng.standard_normal(sl.stop - sl.start) * 1e-7
    r = model.science_opd(0.0, c, [np.zeros(sc.grid.size) for sc in model.screens])
    dm2 = next(d for d in model.dms if d.name == "DM2")
    th = model.directions.theta
    pup = model.science_pupil
    for j in (0, 5, len(th) - 1):
        exact = dm2.surface(pup.x + th[j, 0] * 6500.0, pup.y + th[j, 1] * 6500.0, c[sl])
        np.testing.assert_allclose(r[j], exact, atol=1e-3 * np.abs(exact).max())
    nominal = GaussianDM("DM2", 6500.0, dm2.pitch_m, dm2.coupling, dm2.positions)
    plain = nominal.surface(pup.x, pup.y, c[sl])
    assert np.abs(r[0] - plain).max() > 0.01 * np.abs(plain).max()


def test_grid_sampler_matches_the_exact_surface():
    pos = np.array([[i * 0.8, j * 0.8] for i in range(-3, 4) for j in range(-3, 4)])
    dm = GaussianDM("T", 0.0, 0.8, 0.3, pos, Misregistration(rotation_rad=0.2).affine())
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-2.0, 2.0, 500), rng.uniform(-2.0, 2.0, 500)
    c = rng.standard_normal(len(pos))
    smp = DMGridSampler(dm, x, y, 0.05)
    assert smp.grid.pixel == pytest.approx(0.8 / 32)
    exact = dm.surface(x, y, c)
    np.testing.assert_allclose(smp.sample(c), exact, atol=1e-3 * np.abs(exact).max())


def test_dm_refuses_off_lattice_actuators():
    with pytest.raises(ValueError, match="lattice"):
        GaussianDM("T", 0.0, 0.5, 0.3, np.array([[0.1, 0.0]]))
    with pytest.raises(ValueError, match="coupling"):
        GaussianDM("T", 0.0, 0.5, 1.3, np.array([[0.0, 0.0]]))
