"""LO reconstructor: analytic interaction matrix, rank per validity pattern, combiner."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import dm_model
from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.multirate.lut import all_patterns
from morfeo_calib.tomography.low_order import (
    LO_MODES,
    lo_interaction,
    lo_lut,
    lo_reconstructor,
    lo_to_dm_commands,
)
from morfeo_calib.units import ARCSEC

EXPECTED = {
    1: {"tip", "tilt"},
    2: {"tip", "tilt", "magnification", "rotation"},
}


def test_shapes_and_tip_tilt_rows(mini_cfg):
    d, slices = lo_interaction(mini_cfg)
    assert d.shape == (12, 7)
    assert [s.stop - s.start for s in slices] == [2, 2, 8]
    # every x slope sees tip 1:1, every y slope tilt 1:1 (lenslet rotation 0 in mini)
    for s in slices:
        n = (s.stop - s.start) // 2
        np.testing.assert_allclose(d[s.start : s.start + n, 0], 1.0)
        np.testing.assert_allclose(d[s.start + n : s.stop, 1], 1.0)
    # only the 2x2 sees focus, with zero mean over its subapertures
    assert np.all(d[:4, 6] == 0.0)
    assert abs(d[4:8, 6].sum()) < 1e-9 * np.abs(d[4:8, 6]).max()


def test_observable_modes_per_pattern(mini_cfg):
    d, slices = lo_interaction(mini_cfg)
    lut = lo_lut(mini_cfg)
    for p in all_patterns(3):
        names = {LO_MODES[i] for i in lut.observed[p]}
        rows = np.concatenate(
            [np.arange(s.start, s.stop) for s, v in zip(slices, p, strict=True) if v]
        )
        assert len(names) == np.linalg.matrix_rank(d[rows])
        expected = set(EXPECTED[sum(p)]) if sum(p) < 3 else set(LO_MODES)
        if p[2]:  # the 2x2 adds focus
            expected.add("focus")
        assert names == expected


def test_reduced_reconstructors_exact(mini_cfg):
    d, _ = lo_interaction(mini_cfg)
    lut = lo_lut(mini_cfg)
    rng = np.random.default_rng(1)
    for p, r in lut.matrices.items():
        obs = list(lut.observed[p])
        x = np.zeros(7)
        x[obs] = (
            rng.standard_normal(len(obs))
            * np.array([1e-6, 1e-6, 1e-4, 1e-4, 1e-4, 1e-4, 1e-7])[obs]
        )
        est = r @ (d @ x)
        np.testing.assert_allclose(est, x, rtol=0, atol=1e-10 * np.abs(x).max())
        unobs = [i for i in range(7) if i not in obs]
        assert np.all(r[unobs] == 0.0)


def test_unit_weights_equal_noise_weights_when_fully_determined(mini_cfg):
    r1, o1 = lo_reconstructor(mini_cfg, (True, True, False), noise=True)
    r2, o2 = lo_reconstructor(mini_cfg, (True, True, False), noise=False)
    assert o1 == o2
    np.testing.assert_allclose(r1, r2, atol=1e-9 * np.abs(r1).max())  # square system


@pytest.fixture(scope="module")
def combiner(mini_cfg):
    return lo_to_dm_commands(mini_cfg)


def test_combiner_on_axis(mini_cfg, combiner):
    """On axis, the DM commands for tip/tilt/focus reproduce those modes on the pupil."""
    dt = mini_cfg.telescope.diameter_m
    pts, w, _, _ = plane_grid_samples(dt, dt * mini_cfg.telescope.obstruction_ratio, 0.1)
    z = zernike_basis(range(1, 5), pts[:, 0], pts[:, 1], 0.5 * dt) * np.sqrt(w)[:, None]
    net = 0.0
    for dm in mini_cfg.dms:
        p = dm_model(mini_cfg, dm.name)
        net = net + influence_matrix(p.positions, p.influence, pts) @ combiner[dm.name]
    c = np.linalg.lstsq(z, net * np.sqrt(w)[:, None], rcond=None)[0]
    # tip: 1 rad → Z2 coefficient R/2; focus 1 m RMS → Z4 = 1. Tolerance: fitting error of
    # mini's M4 (10 actuators across the pupil) — 2.7 % on focus, measured.
    np.testing.assert_allclose(c[1, 0], 0.5 * dt / 2, rtol=2e-2)
    np.testing.assert_allclose(c[2, 1], 0.5 * dt / 2, rtol=2e-2)
    np.testing.assert_allclose(c[3, 6], 1.0, rtol=4e-2)
    assert abs(c[3, 0]) < 1e-2 * c[1, 0] and abs(c[1, 6]) < 1e-2
    assert np.all(combiner["DM2"] == 0.0)
    assert all(np.all(v[:, 5] == 0.0) for v in combiner.values())  # rotation → derotator


def test_dc_weights(mini_cfg):
    from morfeo_calib.tomography.low_order import lo_dc_weights, lo_tip_tilt_variances

    var = lo_tip_tilt_variances(mini_cfg)
    w = lo_dc_weights(mini_cfg, (True, False, True))
    assert w[1] == 0.0 and abs(w.sum() - 1.0) < 1e-15
    np.testing.assert_allclose(w[0] / w[2], var[2] / var[0], rtol=1e-12)
    np.testing.assert_allclose(
        lo_dc_weights(mini_cfg, (True, True, True), noise=False), [1 / 3] * 3
    )


def test_dm_plate_scale_is_reconstructed_as_magnification():
    """End to end: DM plate-scale commands → tilts at the NGS → LO estimate (sign, scale)."""
    from morfeo_calib.config import derived, parse_config
    from morfeo_calib.modes.plate_scale import plate_scale_commands
    from tests.conftest import MINI, mutated_yaml

    def finer(d):
        for dm in d["dms"]:
            dm["pitch_m"] *= 0.5

    cfg = parse_config(mutated_yaml(MINI, finer))
    cmd = plate_scale_commands(cfg)
    dt = cfg.telescope.diameter_m
    pts, w, _, _ = plane_grid_samples(dt, dt * cfg.telescope.obstruction_ratio, 0.1)
    z = zernike_basis(range(1, 4), pts[:, 0], pts[:, 1], 0.5 * dt) * np.sqrt(w)[:, None]
    d, slices = lo_interaction(cfg)
    r, obs = lo_reconstructor(cfg)
    assert len(obs) == 7
    for k in range(3):  # magnification, anamorphosis 0, anamorphosis 45
        y = np.zeros(d.shape[0])
        for s, wfs in zip(slices, [x for x in cfg.wfs if x.kind == "lo"], strict=True):
            src = derived.wfs_source(cfg, wfs)
            theta = np.array([src.theta_x, src.theta_y])
            net = 0.0
            for dm in cfg.dms:
                p = dm_model(cfg, dm.name)
                f = influence_matrix(p.positions, p.influence, pts + theta * p.distance_m)
                net = net + f @ cmd[dm.name][:, k]
            c = np.linalg.lstsq(z, net * np.sqrt(w), rcond=None)[0]
            tilt = c[1:3] * 2.0 / (0.5 * dt)
            n = (s.stop - s.start) // 2
            y[s.start : s.start + n] = tilt[0]
            y[s.start + n : s.stop] = tilt[1]
        est = r @ y
        expected = np.zeros(7)
        expected[2 + k] = 1.0
        # plate-scale modes to 0.5 % of one unit (the DM fitting error of test_plate_scale;
        # measured ≤ 0.25 %); tip-tilt below 0.1 % of the 46" field tilt of one unit;
        # focus: no signal on the 2x2.
        np.testing.assert_allclose(est[2:6], expected[2:6], rtol=0, atol=5e-3)
        np.testing.assert_allclose(est[:2], 0.0, rtol=0, atol=1e-3 * 46.0 * ARCSEC)
        assert abs(est[6]) < 1e-12
