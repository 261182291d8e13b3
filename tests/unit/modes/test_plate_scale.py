"""Plate-scale modes: net DM phase along NGS lines of sight is a tilt linear in θ."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import parse_config
from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import dm_model
from morfeo_calib.modes.plate_scale import (
    PLATE_SCALE_MODES,
    plate_scale_commands,
    plate_scale_dms,
    plate_scale_tilt,
)
from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.units import ARCSEC
from tests.conftest import MINI, mutated_yaml

DIRECTIONS_ARCSEC = [(0, 0), (60, 0), (0, -60), (40, 50), (-45, 30)]


def _cfg(pitch_factor: float):
    def mut(d):
        for dm in d["dms"]:
            dm["pitch_m"] *= pitch_factor

    return parse_config(mutated_yaml(MINI, mut))


def _net_zernikes(cfg, cmd):
    """Zernike 1..6 coefficients [m per unit] of the summed DM OPD over the pupil."""
    d = cfg.telescope.diameter_m
    pts, w, _, _ = plane_grid_samples(d, d * cfg.telescope.obstruction_ratio, 0.1)
    z = zernike_basis(range(1, 7), pts[:, 0], pts[:, 1], 0.5 * d) * np.sqrt(w)[:, None]
    out = []
    for th in DIRECTIONS_ARCSEC:
        theta = np.array(th, dtype=float) * ARCSEC
        net = 0.0
        for dm in cfg.dms:
            p = dm_model(cfg, dm.name)
            net = (
                net
                + influence_matrix(p.positions, p.influence, pts + theta * p.distance_m)
                @ (cmd[dm.name])
            )
        out.append(np.linalg.lstsq(z, net * np.sqrt(w)[:, None], rcond=None)[0])
    return np.array(out), 0.5 * d


def _errors(cfg):
    cmd = plate_scale_commands(cfg)
    c, r = _net_zernikes(cfg, cmd)
    theta = np.array(DIRECTIONS_ARCSEC, dtype=float) * ARCSEC
    expected = plate_scale_tilt(PLATE_SCALE_MODES, theta)  # (n_dir, 2, 3) rad
    tilt = c[:, 1:3, :] * 2.0 / r  # Z2/Z3 coefficient → gradient [rad]
    scale = 60 * ARCSEC
    tilt_err = np.abs(tilt - expected).max() / scale
    # focus/astig [m] relative to the Z2 coefficient of a 60" tilt
    hi_err = np.abs(c[:, 3:6, :]).max() / (scale * r / 2.0)
    return cmd, tilt_err, hi_err


@pytest.fixture(scope="module")
def fine():
    return _errors(_cfg(0.5))


def test_only_extreme_dms_move(fine):
    cfg = _cfg(0.5)
    cmd = fine[0]
    low, high = plate_scale_dms(cfg)
    assert (low, high) == ("M4", "DM1")
    assert np.all(cmd["DM2"] == 0.0)
    assert cmd["M4"].shape[1] == cmd["DM1"].shape[1] == 3
    assert np.abs(cmd["M4"]).max() > 0 and np.abs(cmd["DM1"]).max() > 0


def test_net_phase_is_field_tilt(fine):
    _, tilt_err, hi_err = fine
    # tilt = M θ to 0.5 % of a 60" tilt, focus/astig below 0.5 % of it
    assert tilt_err < 5e-3
    assert hi_err < 5e-3


def test_error_is_fitting_error_and_converges():
    _, coarse_tilt, coarse_hi = _errors(_cfg(1.0))
    _, fine_tilt, fine_hi = _errors(_cfg(0.5))
    assert fine_tilt < coarse_tilt / 5
    assert fine_hi < coarse_hi / 5


def test_tilt_matrices():
    t = plate_scale_tilt(PLATE_SCALE_MODES, np.array([[2.0, 3.0]]))[0]
    np.testing.assert_array_equal(t, [[2.0, 2.0, 3.0], [3.0, -3.0, 2.0]])
