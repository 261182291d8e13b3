"""The restricted configuration view a stage computes with."""

from __future__ import annotations

import pickle

import pytest

from morfeo_calib.pipeline.view import UndeclaredRead, restricted


def test_declared_fields_and_below_are_returned_as_they_are(mini_cfg):
    v = restricted(mini_cfg, ["telescope", "atmosphere.r0_m"], "stage 'x'")
    assert v.telescope is mini_cfg.telescope
    assert v.telescope.diameter_m == mini_cfg.telescope.diameter_m
    assert v.atmosphere.r0_m == mini_cfg.atmosphere.r0_m


def test_undeclared_field_raises_naming_stage_and_field(mini_cfg):
    v = restricted(mini_cfg, ["atmosphere.r0_m"], "stage 'x'")
    with pytest.raises(UndeclaredRead, match=r"stage 'x' read configuration field 'compute'"):
        _ = v.compute
    with pytest.raises(UndeclaredRead, match=r"'atmosphere.outer_scale_m'"):
        _ = v.atmosphere.outer_scale_m
    with pytest.raises(UndeclaredRead, match="not a declared field"):
        v.model_dump()  # reads everything: refused


def test_star_paths_map_over_list_elements(mini_cfg):
    v = restricted(mini_cfg, ["dms.*.pitch_m", "dms.*.name"])
    assert [d.pitch_m for d in v.dms] == [d.pitch_m for d in mini_cfg.dms]
    assert len(v.dms) == len(mini_cfg.dms)
    with pytest.raises(UndeclaredRead, match=r"'dms\.\*\.misregistration'"):
        _ = v.dms[0].misregistration


def test_view_is_read_only_and_picklable(mini_cfg):
    v = restricted(mini_cfg, ["telescope"])
    with pytest.raises(TypeError, match="read-only"):
        v.telescope = None
    w = pickle.loads(pickle.dumps(v))
    assert w.telescope == mini_cfg.telescope
    with pytest.raises(UndeclaredRead):
        _ = w.wfs


def test_tracing_records_leaf_reads_instead_of_raising(mini_cfg):
    seen: set[str] = set()
    v = restricted(mini_cfg, ["telescope"], record=seen)
    assert v.compute.dtype == mini_cfg.compute.dtype
    _ = [d.pitch_m for d in v.dms]
    assert seen == {"compute.dtype", "dms.pitch_m"}
