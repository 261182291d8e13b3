"""Node grids, node conditions and the nearest-node segmentation of a sampled coordinate."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from morfeo_calib.errors import MorfeoError
from morfeo_calib.schedule import intervals as iv
from morfeo_calib.schedule import timeline as tl


def test_segments_switch_at_half_integers_linearly_interpolated():
    t = np.array([0.0, 10.0, 20.0])
    x = np.array([0.2, 0.8, 3.0])  # crosses 0.5 at t=5, then 1.5, 2.5 between 10 and 20
    segs = tl.segments(t, x)
    assert [s[0] for s in segs] == [0, 1, 2, 3]
    assert segs[0][2] == pytest.approx(5.0)
    assert segs[1][2] == pytest.approx(10.0 + 0.7 / 2.2 * 10.0)
    assert segs[2][2] == pytest.approx(10.0 + 1.7 / 2.2 * 10.0)
    assert segs[-1][2] == 20.0
    for a, b in zip(segs, segs[1:], strict=False):
        assert a[2] == b[1]  # contiguous
    down = tl.segments(t, -x)
    assert [s[0] for s in down] == [0, -1, -2, -3]


def test_default_grids_are_the_allowed_spacings_floored(mini_cfg):
    g = tl.node_grids(mini_cfg)
    assert g.ho_step_deg <= g.ho_allowed_deg < g.ho_step_deg + 1e-3
    assert g.ho_allowed_deg == pytest.approx(math.degrees(iv.ho_allowed_step(mini_cfg)[0]))
    assert g.lo_step_deg == 1.145 and g.ref_step_deg == pytest.approx(2.864)


def _with(cfg, **kw):
    return cfg.model_copy(update={"schedule": cfg.schedule.model_copy(update=kw)})


def test_a_coarser_grid_is_refused_a_finer_one_kept(mini_cfg):
    assert tl.node_grids(_with(mini_cfg, ho_node_step_deg=0.5)).ho_step_deg == 0.5
    with pytest.raises(MorfeoError, match="ho_node_step_deg = 2° is coarser"):
        tl.node_grids(_with(mini_cfg, ho_node_step_deg=2.0))
    with pytest.raises(MorfeoError, match="ref_node_step_deg"):
        tl.node_grids(_with(mini_cfg, ref_node_step_deg=3.0))


def test_node_conditions(mini_cfg):
    g = tl.node_grids(mini_cfg)
    c = tl.node_conditions(mini_cfg, g, "ho", 10)
    assert c["elevation_deg"] == pytest.approx(90.0 - 10 * g.ho_step_deg)
    assert c["pfdm_rotation_deg"] == pytest.approx(c["elevation_deg"] - 90.0)
    flipped = _with(mini_cfg, nasmyth_sign=-1, pfdm_reference_elevation_deg=60.0)
    c2 = tl.node_conditions(flipped, tl.node_grids(flipped), "ho", 10)
    assert c2["pfdm_rotation_deg"] == pytest.approx(60.0 - c2["elevation_deg"])
    # field rotation wraps into (-180, 180]
    k = int(200.0 / g.lo_step_deg)
    assert tl.node_conditions(mini_cfg, g, "lo", k)["field_rotation_deg"] == pytest.approx(
        k * g.lo_step_deg - 360.0
    )
    assert tl.node_conditions(mini_cfg, g, "lo", -3)["field_rotation_deg"] == pytest.approx(
        -3 * g.lo_step_deg
    )


def test_ref_node_conditions_without_ref_wfs_is_a_clear_error(mini_cfg):
    g = dataclasses.replace(tl.node_grids(mini_cfg), ref_step_deg=None, ref_allowed_deg=None)
    with pytest.raises(ValueError, match="no Ref WFS"):
        tl.node_conditions(mini_cfg, g, "ref", 1)


def test_night_origin_is_local_noon(mini_cfg):
    from morfeo_calib.schedule.geometry import SiteLocation

    site = SiteLocation.from_config(mini_cfg.site)
    t0 = tl.night_origin(site, "2026-12-17")
    assert t0.isot.startswith("2026-12-17T16:40")  # 12 h + 70.192°/15 = 16.68 h UTC
    for bad in ("2026-13-01", "17/12/2026", "2026-12-17T03:00"):
        with pytest.raises(MorfeoError, match="YYYY-MM-DD"):
            tl.night_origin(site, bad)
