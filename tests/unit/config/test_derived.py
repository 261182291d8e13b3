"""Derived geometry against hand calculations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.units import ARCSEC


def test_airmass_and_lgs_range(morfeo_cfg):
    assert derived.airmass(morfeo_cfg) == pytest.approx(1 / math.cos(math.radians(30)))
    assert derived.lgs_range_m(morfeo_cfg) == pytest.approx(90e3 / math.cos(math.radians(30)))
    assert derived.lgs_range_m(morfeo_cfg, 0.0) == pytest.approx(90e3)
    assert derived.lgs_range_m(morfeo_cfg, 60.0) == pytest.approx(180e3)


def test_r0_from_seeing(morfeo_cfg):
    # 0.98 λ/r0 = seeing: 0.65″ at 500 nm → r0 = 15.55 cm.
    assert derived.r0_zenith_m(morfeo_cfg) == pytest.approx(0.98 * 500e-9 / (0.65 * ARCSEC))
    assert derived.r0_zenith_m(morfeo_cfg) == pytest.approx(0.1555, abs=5e-4)
    x = derived.airmass(morfeo_cfg)
    assert derived.r0_los_m(morfeo_cfg) == pytest.approx(derived.r0_zenith_m(morfeo_cfg) * x**-0.6)


def test_r0_without_seeing_or_r0_names_the_fields(mini_cfg):
    atm = mini_cfg.atmosphere.model_copy(update={"seeing_arcsec": None, "r0_m": None})
    cfg = mini_cfg.model_copy(update={"atmosphere": atm})
    with pytest.raises(ValueError, match="seeing_arcsec.*r0_m"):
        derived.r0_zenith_m(cfg)


def test_lgs_directions_follow_the_sky_convention(morfeo_cfg):
    srcs = derived.lgs_sources(morfeo_cfg)
    assert [s.name for s in srcs] == [f"LGS{k}" for k in range(1, 7)]
    s1 = srcs[0]  # PA 30°: (θx, θy) = r (cos PA, sin PA)
    r = 45 * ARCSEC
    assert (s1.theta_x, s1.theta_y) == pytest.approx((r * math.cos(math.pi / 6), r * 0.5))
    assert all(s.theta == pytest.approx(r) for s in srcs)


def test_footprints_compress_and_shift(morfeo_cfg):
    src = derived.lgs_sources(morfeo_cfg)[1]  # PA 90°
    h = 17500.0
    fp = derived.footprint_on(morfeo_cfg, src, h)
    H = derived.lgs_range_m(morfeo_cfg)
    assert fp.diameter == pytest.approx(38.5 * (1 - h / H))
    assert fp.x == pytest.approx(0.0, abs=1e-9)
    assert fp.y == pytest.approx(45 * ARCSEC * h)
    ngs = derived.ngs_sources(morfeo_cfg)[0]
    assert derived.footprint_on(morfeo_cfg, ngs, h).diameter == pytest.approx(38.5)


def test_valid_subapertures_full_scale(morfeo_cfg):
    counts = [derived.n_valid_subapertures(morfeo_cfg, w) for w in morfeo_cfg.wfs]
    lgs = counts[:6]
    # ~3270 valid of 68×68 for the ELT pupil (DESIGN.md); rotation changes a few dozen.
    assert all(3150 <= c <= 3300 for c in lgs)
    assert 37500 <= 2 * sum(lgs) <= 39500
    assert counts[6:9] == [1, 1, 4]


def test_valid_subapertures_unrotated_grid_is_symmetric(morfeo_cfg):
    w = morfeo_cfg.wfs[0].model_copy(update={"lenslet_rotation_deg": 0.0})
    m = derived.valid_subaperture_map(morfeo_cfg, w)
    assert int(m.sum()) == 3268
    assert np.array_equal(m, m[::-1, :]) and np.array_equal(m, m[:, ::-1])


def test_projection_presets_are_table4(morfeo_cfg):
    th, w = derived.projection_directions(morfeo_cfg)
    assert th.shape == (17, 2) and w.sum() == pytest.approx(1.0, abs=1e-15)
    r = np.hypot(th[:, 0], th[:, 1]) / ARCSEC
    assert sorted(set(np.round(r, 6))) == [0.0, 30.0, 80.0]
    small = morfeo_cfg.model_copy(
        update={
            "projection": morfeo_cfg.projection.model_copy(update={"field": "small_science_fov"})
        }
    )
    r2 = np.hypot(*derived.projection_directions(small)[0].T) / ARCSEC
    assert sorted(set(np.round(r2, 6))) == [0.0, 10.0, 80.0]
    assert derived.raw_projection_weight_sum(morfeo_cfg) == pytest.approx(1.0002)


def test_dm_actuator_counts_near_the_seed(morfeo_cfg):
    n = {dm.name: len(derived.dm_actuator_positions(morfeo_cfg, dm)) for dm in morfeo_cfg.dms}
    assert 4519 <= n["M4"] <= 5352  # ~4500 usable of 5352 (seed Table 1)
    assert 1100 <= n["DM2"] <= 1200  # 1147 actuators
    assert 1026 <= n["DM1"] <= 1100  # 1026 actuators


def test_summary_is_json_serialisable(mini_cfg):
    import json

    s = derived.summary(mini_cfg)
    json.dumps(s)
    assert s["wfs"]["LGSWFS1"]["slopes"] == 2 * s["wfs"]["LGSWFS1"]["valid_subapertures"]
