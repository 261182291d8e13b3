"""The paired node penalty (:func:`morfeo_calib.schedule.tolerance.node_penalties`) on the
gate's mini products, on a short run: the same products against themselves add exactly
nothing (same screens, same noise draws), and products that differ add a residual whose
RMS bounds the change of the field residual (triangle inequality) — what makes it the
added error, whatever its correlation with the rest. The node-spacing figures themselves
are the heavy test_schedule_node_tolerance.py."""

from __future__ import annotations

from dataclasses import replace

import pytest

from morfeo_calib.runner.gate import GateThresholds
from morfeo_calib.runner.loop import load_products
from morfeo_calib.schedule.tolerance import node_penalties

STEPS = 60  # the pairing does not depend on the run length


def test_pairing_is_exact_and_bounds_the_residual_change(mini_cfg, gate_store):
    el = 60.0
    products = load_products(mini_cfg, gate_store, el, ngs_loops=False)
    th = replace(GateThresholds.from_config(mini_cfg), steps=STEPS)
    detuned = replace(products, mc=0.8 * products.mc)  # a different (worse) node
    pen, res_e, res = node_penalties(
        mini_cfg, products, {"same": products, "detuned": detuned},
        elevation_deg=el, seed=1, thresholds=th,
    )  # fmt: skip
    same = pen["same"]
    assert same.samples > 0
    assert same.penalty_nm < 1e-6
    assert same.node_wfe_nm == pytest.approx(same.exact_wfe_nm, rel=1e-12)
    d = pen["detuned"]
    assert d.penalty_nm > 1.0
    assert d.exact_wfe_nm == res_e.field_mean(res_e.wfe_nm)
    assert abs(d.node_wfe_nm - d.exact_wfe_nm) <= d.penalty_nm + 1e-9
    assert d.node_wfe_nm == res["detuned"].field_mean(res["detuned"].wfe_nm)
