"""Issue 30: ``build --dry-run`` showed 0 MiB / 0 GFLOP for the stages without an
estimate (the default one). Every stage of the default graph has a positive memory and
FLOP estimate for each product it plans on mini, and the stages estimated here hold at
least the product they write (checked against the built products' own sizes)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.pipeline.build import _NoStore, plan
from morfeo_calib.pipeline.registry import default_graph

#: The stages whose estimates issue 30 added; their memory covers their product.
ESTIMATED_HERE = {
    "multirate_lut", "ref_reconstructor", "lo_reconstructor", "virtual_to_physical",
    "ttf_filter", "polc",
}  # fmt: skip


@pytest.fixture(scope="module")
def items(mini_cfg):
    return plan(mini_cfg, default_graph(), _NoStore())


def test_every_stage_of_the_default_graph_has_a_positive_estimate(items):
    names = {st.name for st in default_graph().order(None)}
    assert {it.stage.name for it in items} == names
    for it in items:
        e = it.estimate
        assert np.isfinite(e.memory_bytes) and e.memory_bytes > 0, (it.stage.name, it.conditions)
        assert np.isfinite(e.flops) and e.flops > 0, (it.stage.name, it.conditions)


def test_a_multirate_pattern_costs_less_than_all_sensors_valid(items):
    """The pattern's reconstructor has the slopes of its valid sensors only."""
    lut = [it for it in items if it.stage.name == "multirate_lut"]
    for loop in ("lo", "ref"):
        mine = [it for it in lut if it.conditions["loop"] == loop]
        full = max(mine, key=lambda it: sum(it.conditions["validity"]))
        assert all(full.conditions["validity"])
        assert all(it.estimate.flops <= full.estimate.flops for it in mine)
        assert min(it.estimate.flops for it in mine) < full.estimate.flops


def test_a_misregistered_dm_costs_the_fit_of_its_modes(mini_cfg):
    stage = next(st for st in default_graph().order(None) if st.name == "virtual_to_physical")
    ideal = stage.cost(mini_cfg, {})
    dms = list(mini_cfg.dms)
    shift = dms[1].misregistration.model_copy(update={"shift_x_m": 0.05})
    dms[1] = dms[1].model_copy(update={"misregistration": shift})
    shifted = stage.cost(mini_cfg.model_copy(update={"dms": tuple(dms)}), {})
    assert shifted.flops > 100 * ideal.flops and shifted.memory_bytes > ideal.memory_bytes


def test_the_estimated_stages_hold_at_least_their_product(full_build, mini_cfg):
    store, built_items, _, _ = full_build
    checked = set()
    for it in built_items:
        if it.stage.name not in ESTIMATED_HERE:
            continue
        product = store.read(it.key, verify=False)
        nbytes = sum(d.data.nbytes for d in product.datasets.values())
        assert it.stage.cost(mini_cfg, it.conditions).memory_bytes >= nbytes, it.stage.name
        checked.add(it.stage.name)
    assert checked == ESTIMATED_HERE
