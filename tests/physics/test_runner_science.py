"""Runner science metrics: directions, residual WFE, Maréchal Strehl, tip-tilt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.runner.science import (
    K_BAND_M,
    SciencePupil,
    field_grid,
    marechal_strehl,
    piston_removed_rms,
    science_directions,
)
from morfeo_calib.units import ARCSEC, MAS


def test_marechal_strehl_of_known_rms():
    sigma_half = K_BAND_M / (2 * math.pi) * math.sqrt(math.log(2))
    assert marechal_strehl(sigma_half) == pytest.approx(0.5)
    assert marechal_strehl(100e-9) == pytest.approx(math.exp(-((2 * math.pi * 100 / 2200) ** 2)))
    assert marechal_strehl(0.0) == 1.0
    assert marechal_strehl(100e-9, 1.65e-6) < marechal_strehl(100e-9)


def test_directions_field_grid_and_table4(mini_cfg):
    d = science_directions(mini_cfg)
    proj, w = derived.projection_directions(mini_cfg)
    assert len(d) == 25
    np.testing.assert_allclose(d.theta[: len(proj)], proj)
    assert d.projection_weight.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(d.projection_weight[: len(proj)], w)
    assert d.in_field.sum() == 9 and d.in_field[0]  # the centre is shared
    r = np.hypot(*d.theta[d.in_field].T) / ARCSEC
    assert r.max() == pytest.approx(20 * math.sqrt(2)) and r.max() <= 30.0
    assert len(field_grid(mini_cfg, 10.0)) == 29  # |(i, j)| ≤ 3 on a 10″ lattice
    assert len(set(d.labels)) == len(d)


def test_residual_wfe_removes_piston_and_tilt_is_measured(mini_cfg):
    pup = SciencePupil(mini_cfg)
    assert pup.n_points == int(derived.pupil(mini_cfg).mask(80).sum())
    rng = np.random.default_rng(0)
    z = rng.standard_normal(pup.n_points)
    z = 50e-9 * (z - z.mean()) / z.std()
    tx, ty = 3 * MAS, -4 * MAS  # OPD gradient [rad]
    opd = np.stack([z, z + 1e-6, tx * pup.x + ty * pup.y + 2e-7])
    res = pup.evaluate(opd)
    assert res.wfe_m[0] == pytest.approx(50e-9) and res.wfe_m[1] == pytest.approx(50e-9)
    assert res.strehl[0] == pytest.approx(math.exp(-((2 * math.pi * 50 / 2200) ** 2)))
    assert res.tip_tilt_rad[2] == pytest.approx((tx, ty), rel=1e-10)
    assert res.tip_tilt_mas[2] == pytest.approx(5.0, rel=1e-10)
    tilt_rms = piston_removed_rms(tx * pup.x + ty * pup.y)
    assert res.wfe_m[2] == pytest.approx(tilt_rms)
    # Tilt of an arbitrary residual: the least-squares plane, added to a known one.
    fit = np.linalg.lstsq(np.column_stack([np.ones(pup.n_points), pup.x, pup.y]), z, rcond=None)
    np.testing.assert_allclose(res.tip_tilt_rad[0], fit[0][1:], rtol=1e-9)
    both = pup.evaluate(z + tx * pup.x + ty * pup.y)
    np.testing.assert_allclose(both.tip_tilt_rad[0], fit[0][1:] + [tx, ty], rtol=1e-9)
