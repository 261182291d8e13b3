"""Node tolerance in closed loop (mini): the gate at an elevation half-way between two HO
nodes, run with the nearest node's products against a runner whose post-focal DMs sit at
the true PFDM angle, passes with a science residual penalty (vs the exact node, same seed)
below the seed's 10 nm RMS budget; with the nearest node of a grid 3× coarser than planned
the gate fails (the per-DM interaction check of DM2 and DM1): the criterion is not vacuous.

Measured (seed 0, 400 frames; field RMS residual of the exact node 493.8 nm): half-way
492.2 nm, 3× grid 489.1 nm — the closed-loop science residual does not register the
mismatch on mini (the nodes at higher elevation also assume less turbulence); the per-DM
interaction mismatch does: DM2/DM1 0.010/0.005 exact, 0.041/0.035 half-way (≤ 0.06),
0.119/0.102 on the 3× grid (docs/schedule.md).
"""

from __future__ import annotations

import math

import pytest

from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.gate import runner_options, validate_products
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.physical_model import RunnerOptions
from morfeo_calib.runner.propagation import Misregistration
from morfeo_calib.schedule.timeline import node_grids

TRUE_ELEVATION = 60.0
BUDGET_NM = 10.0


def _node(cfg, el: float) -> dict:
    s = cfg.schedule
    pf = s.nasmyth_sign * (el - s.pfdm_reference_elevation_deg)
    return {"elevation_deg": round(el, 6), "pfdm_rotation_deg": round(pf, 6)}


@pytest.mark.heavy
def test_half_way_passes_and_a_3x_grid_fails(mini_cfg, tmp_path):
    cfg = mini_cfg
    step = node_grids(cfg).ho_step_deg
    nodes = {
        "exact": _node(cfg, TRUE_ELEVATION),
        "half": _node(cfg, TRUE_ELEVATION + 0.5 * step),  # half-way: both nodes as far
        "coarse": _node(cfg, TRUE_ELEVATION + 1.5 * step),  # half-way on a 3× grid
    }
    store = Store(tmp_path)
    targets = ["command_matrix", "polc", "temporal_filters", "modal_bases"]
    run_plan(
        cfg,
        plan(cfg, default_graph(), store, targets, list(nodes.values())),
        store,
        make_executor(workers=2),
    )
    truth = nodes["exact"]["pfdm_rotation_deg"]
    rot = Misregistration(rotation_rad=math.radians(truth))
    opt = runner_options(cfg, RunnerOptions(dm_misregistration={"DM2": rot, "DM1": rot}))
    out = {}
    for name, n in nodes.items():
        products = load_products(
            cfg,
            store,
            n["elevation_deg"],
            ngs_loops=False,
            node={"pfdm_rotation_deg": n["pfdm_rotation_deg"]},
        )
        rep, res = validate_products(
            cfg, products, elevation_deg=TRUE_ELEVATION, seed=0, options=opt
        )
        checks = {c.name: c for c in rep.checks}
        out[name] = (rep, res.field_mean(res.wfe_nm), checks)
    exact_rms = out["exact"][1]
    assert out["exact"][0].passed, out["exact"][0].summary()
    half_rep, half_rms, _ = out["half"]
    assert half_rep.passed, half_rep.summary()
    penalty = math.sqrt(max(0.0, half_rms**2 - exact_rms**2))
    assert penalty < BUDGET_NM, (half_rms, exact_rms)
    coarse_rep, _, coarse_checks = out["coarse"]
    assert not coarse_rep.passed
    assert not coarse_checks["dm_interaction_DM2"].passed
    assert not coarse_checks["dm_interaction_DM1"].passed
    # the exact node passes the same checks: the failure is the node's geometry
    assert out["exact"][2]["dm_interaction_DM2"].passed
