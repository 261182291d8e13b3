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
    # LO / Ref: the largest 360°/N not above the allowed spacing (the grid closes)
    for step, allowed in ((g.lo_step_deg, g.lo_allowed_deg), (g.ref_step_deg, g.ref_allowed_deg)):
        n = 360.0 / step
        assert n == pytest.approx(round(n), abs=1e-9)
        assert step <= allowed < 360.0 / (round(n) - 1)
    assert g.nodes_per_turn("lo") == 315 and g.nodes_per_turn("ref") == 126


def _with(cfg, **kw):
    return cfg.model_copy(update={"schedule": cfg.schedule.model_copy(update=kw)})


def test_a_coarser_grid_is_refused_a_finer_one_kept(mini_cfg):
    assert tl.node_grids(_with(mini_cfg, ho_node_step_deg=0.5)).ho_step_deg == 0.5
    with pytest.raises(MorfeoError, match="ho_node_step_deg = 2° is coarser"):
        tl.node_grids(_with(mini_cfg, ho_node_step_deg=2.0))
    with pytest.raises(MorfeoError, match="ref_node_step_deg"):
        tl.node_grids(_with(mini_cfg, ref_node_step_deg=3.0))


def test_a_field_rotation_step_must_divide_360(mini_cfg):
    assert tl.node_grids(_with(mini_cfg, lo_node_step_deg=1.0)).nodes_per_turn("lo") == 360
    with pytest.raises(MorfeoError, match="does not divide 360"):
        tl.node_grids(_with(mini_cfg, lo_node_step_deg=1.1))
    with pytest.raises(MorfeoError, match="does not divide 360"):
        tl.node_grids(_with(mini_cfg, ref_node_step_deg=2.5 + 1e-3))


def test_nodes_one_turn_apart_are_the_same_node(mini_cfg):
    g = tl.node_grids(mini_cfg)
    n = g.nodes_per_turn("lo")
    for k in (-7, 0, 3, 200, n - 1):
        assert tl.canonical_index(g, "lo", k + n) == tl.canonical_index(g, "lo", k)
        assert tl.node_conditions(mini_cfg, g, "lo", k + 2 * n) == tl.node_conditions(
            mini_cfg, g, "lo", k
        )
        assert 0 <= tl.canonical_index(g, "lo", k) < n
    assert tl.canonical_index(g, "ho", -3) == -3


def test_refinement_resolves_a_fast_rotation_and_reports_a_jump():
    period = 100.0
    t = np.linspace(0.0, 10.0, 6)  # 2 s sampling

    def fast(sec):  # up to 30 node spacings per second around t = 5 s, 60 in all
        return np.mod(30.0 * np.tanh(sec - 5.0), period)

    sec, x, unresolved = tl.refined_seconds(fast, t, period)
    assert np.max(np.abs(np.diff(x))) <= 0.5 and unresolved == []
    assert np.allclose(x - x[0], 30.0 * np.tanh(sec - 5.0) - 30.0 * np.tanh(-5.0))

    def jump(sec):  # a true discontinuity cannot be resolved: it is reported
        return np.where(sec < 5.0, 0.0, 20.0)

    _, _, unresolved = tl.refined_seconds(jump, t, period)
    assert len(unresolved) == 1
    a, b = unresolved[0]
    assert a < 5.0 <= b and b - a <= 2 * tl.MIN_REFINED_STEP_S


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


def _node_at(plan, loop, t):
    for s in plan.segments:
        if s.loop == loop and s.start_s <= t < s.end_s:
            return s.index
    return None


@pytest.mark.slow
def test_north_of_zenith_transit_names_the_same_nodes_in_every_plan(mini_cfg):
    """A target transiting north of the zenith (Dec −20° at latitude −24.6°): its
    parallactic angle swings through 180°. The full night's plan, a plan started after
    transit and ``next`` at instants after transit name the same LO and Ref nodes."""
    from morfeo_calib.schedule.geometry import Target

    tgt = Target.from_degrees(60.0, -20.0)
    full = tl.night_plan(mini_cfg, tgt, "2026-12-17")
    ho = [s for s in full.segments if s.loop == "ho"]
    transit = max(ho, key=lambda s: s.conditions["elevation_deg"])
    t_after = transit.end_s + 600.0
    start = (full.t0 + t_after * _u().s).isot
    late = tl.night_plan(mini_cfg, tgt, "2026-12-17", start=start)
    checked = 0
    for dt in np.arange(60.0, 3 * 3600.0, 397.0):
        t = t_after + dt
        if t >= full.window_s[1] - 1.0:
            break
        for loop in ("lo", "ref"):
            a, b = _node_at(full, loop, t), _node_at(late, loop, t)
            assert a is not None and a == b, (loop, t)
            when = (full.t0 + t * _u().s).isot
            _, segs = tl.current_nodes(mini_cfg, tgt, when)
            assert {s.loop: s.index for s in segs}[loop] == a, (loop, when)
            checked += 1
    assert checked >= 10


def _u():
    import astropy.units as u

    return u


def test_next_refuses_daylight(mini_cfg):
    from morfeo_calib.schedule.geometry import Target

    with pytest.raises(MorfeoError, match="not dark"):
        tl.current_nodes(mini_cfg, Target.from_degrees(300.0, -30.0), "2026-12-18T18:00:00")
