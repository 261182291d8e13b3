"""The PFDM and field rotation conditions: what they change, and which keys they touch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.pipeline.build import plan
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.schedule import conditions as sc


class _Empty:
    def has(self, key: str) -> bool:
        return False


def _keys(cfg, node):
    out: dict[str, set[str]] = {}
    for it in plan(cfg, default_graph(), _Empty(), None, [node]):
        out.setdefault(it.stage.name, set()).add(it.key)
    return out


def test_rotated_composes_with_the_configured_placement():
    m = Misregistration(shift_x_m=0.3, shift_y_m=-0.1, rotation_rad=0.01, magnification=0.02)
    rho = math.radians(7.0)
    pts = np.array([[1.0, 2.0], [-3.0, 0.5], [0.0, 0.0]])
    c, s = math.cos(rho), math.sin(rho)
    expect = m.dm_to_beam()(pts) @ np.array([[c, -s], [s, c]]).T
    assert np.allclose(sc.rotated(m, rho).dm_to_beam()(pts), expect)
    assert sc.rotated(m, 0.0) is m


def test_only_post_focal_dms_turn(mini_cfg):
    node = {"pfdm_rotation_deg": 2.0}
    m4, dm2, dm1 = mini_cfg.dms
    assert sc.dm_placement(mini_cfg, m4, node).is_identity
    assert sc.dm_placement(mini_cfg, dm2, node).rotation_rad == pytest.approx(math.radians(2.0))
    assert sc.dm_placement(mini_cfg, dm1, {}).is_identity
    only_dm1 = mini_cfg.model_copy(
        update={"schedule": mini_cfg.schedule.model_copy(update={"post_focal_dms": ("DM1",)})}
    )
    assert sc.dm_placement(only_dm1, dm2, node).is_identity
    shifted = dm1.model_copy(update={"misregistration": DMMisregistration(shift_x_m=0.2)})
    got = sc.dm_placement(mini_cfg, shifted, {"pfdm_rotation_deg": 90.0})
    assert (got.shift_x_m, got.shift_y_m) == pytest.approx((0.0, 0.2))


def test_ngs_frame_turns_the_asterism_and_the_ngs_lenslets_only(mini_cfg):
    turned = sc.ngs_frame(mini_cfg, {"field_rotation_deg": 3.0})
    for a, b in zip(mini_cfg.ngs, turned.ngs, strict=True):
        assert b.position_angle_deg == pytest.approx(a.position_angle_deg + 3.0)
    for a, b in zip(mini_cfg.wfs, turned.wfs, strict=True):
        d = 3.0 if a.kind in ("lo", "ref") else 0.0
        assert b.lenslet_rotation_deg == pytest.approx(a.lenslet_rotation_deg + d)
    assert sc.ngs_frame(mini_cfg, {}) is mini_cfg


def test_a_pfdm_angle_alone_rebuilds_the_dm_chain_only(mini_cfg):
    """Layer interaction, reconstructors, TTF, projection P and the NGS products live in
    the fixed frame: a new PFDM angle at the same elevation keeps them."""
    a = _keys(mini_cfg, {"elevation_deg": 60.0, "pfdm_rotation_deg": -30.0})
    b = _keys(mini_cfg, {"elevation_deg": 60.0, "pfdm_rotation_deg": -29.7})
    changed = {n for n in a if a[n] != b[n]}
    assert changed == {
        "interaction",
        "virtual_to_physical",
        "command_matrix",
        "polc",
        "degraded_command_matrix",
    }
    assert "projection" not in changed and "reconstructor" not in changed


def test_a_field_rotation_rebuilds_the_ngs_products_only(mini_cfg):
    a = _keys(mini_cfg, {"elevation_deg": 60.0, "field_rotation_deg": 0.0})
    b = _keys(mini_cfg, {"elevation_deg": 60.0, "field_rotation_deg": 1.146})
    changed = {n for n in a if a[n] != b[n]}
    # ref_gain_lut follows its input, the Ref reconstructor (its modal noise propagation)
    assert changed == {"lo_reconstructor", "ref_reconstructor", "multirate_lut", "ref_gain_lut"}


def test_a_ref_node_holds_what_a_field_rotation_rebuilds(mini_cfg):
    """Every Ref-side product a field rotation rebuilds is a target of the Ref node (so a
    ``schedule build`` node is complete): the gain table included, whose gains follow the
    modal noise of the Ref reconstructor (mini, R = 12 at 100 Hz: 63 nm per frame at 0°,
    67.5 nm at 30°; R = 21: gain 2.80e-6 and 2.67e-6). The LGS-path NCPA LUT does not turn
    with the field and is no node product."""
    from morfeo_calib.schedule.products import node_items

    def ref_keys(rho):
        node = {"elevation_deg": 60.0, "field_rotation_deg": rho}
        items = node_items(mini_cfg, default_graph(), _Empty(), "ref", node)
        out: dict[str, set[str]] = {}
        for it in items:
            out.setdefault(it.stage.name, set()).add(it.key)
        return out

    a, b = ref_keys(0.0), ref_keys(1.146)
    assert {"ref_reconstructor", "multirate_lut", "ref_gain_lut"} <= set(a)
    assert "ncpa_lut" not in a and "lo_reconstructor" not in a
    changed = {n for n in a if a[n] != b[n]}
    assert changed == {"ref_reconstructor", "multirate_lut", "ref_gain_lut"}
    whole = _keys(mini_cfg, {"elevation_deg": 60.0, "field_rotation_deg": 0.0})
    assert a["ref_gain_lut"] == whole["ref_gain_lut"]  # the pipeline's keys


def test_no_condition_is_angle_zero_and_keeps_plain_build_keys(mini_cfg):
    """A node without the new conditions hashes as before (conditions absent)."""
    plain = _keys(mini_cfg, {"elevation_deg": 60.0})
    zero = _keys(mini_cfg, {"elevation_deg": 60.0, "pfdm_rotation_deg": 0.0})
    assert plain["projection"] == zero["projection"]
    assert plain["interaction"] != zero["interaction"]  # the condition is recorded


def test_ngs_valid_maps_do_not_depend_on_the_field_rotation(mini_cfg, morfeo_cfg):
    """The RTC's slope layout of a rotating NGS WFS stays fixed over the rotations."""
    from morfeo_calib.config import derived

    for cfg in (mini_cfg, morfeo_cfg):
        for rho in np.arange(0.0, 360.0, 7.5):
            turned = sc.ngs_frame(cfg, {"field_rotation_deg": float(rho)})
            for a, b in zip(cfg.wfs, turned.wfs, strict=True):
                if a.kind != "lgs":
                    assert np.array_equal(
                        derived.valid_subaperture_map(cfg, a),
                        derived.valid_subaperture_map(turned, b),
                    ), (a.name, rho)
