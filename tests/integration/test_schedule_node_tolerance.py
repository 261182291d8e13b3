"""Node tolerance in closed loop (mini): the gate at an elevation half-way between two HO
nodes, run with the nearest node's products against a runner whose post-focal DMs sit at
the true PFDM angle, passes with a science residual penalty (vs the exact node) below the
seed's 10 nm RMS budget; with the nearest node of a grid 3× coarser than planned the
penalty exceeds the budget and the gate fails (the per-DM interaction check of DM2 and
DM1): the criterion is not vacuous.

The penalty is the paired added residual of :mod:`morfeo_calib.schedule.tolerance`: both
product sets in the gate's loop on one model (same screens, same noise draws), the RMS of
the difference of the two science residuals (the DM shape of the command difference).
Why not the difference of the residuals themselves: on mini the exact node's field RMS
residual is ~490 nm, so a 10 nm added error moves it by 0.1 nm, and the node's other
elevation (another airmass: other turbulence priors and noise weights) lowers it by a few
nm — the quadrature difference √(σ_node² − σ_exact²) is then 0 at both spacings (measured:
exact 485.2 nm, half-way 483.9 nm, 3× grid 481.6 nm), the criterion vacuous.

Measured (seed 0, 400 frames, loaded 2-core machine): paired penalty 5.8 nm half-way on
the planned grid (mismatch 0.05 of DM1's pitch at its meta-pupil edge), 17.2 nm on the 3×
grid (0.15 pitch); the node's PFDM angle alone at the exact elevation gives 5.0 nm
half-way, so the rotation is most of it. DM2/DM1 interaction mismatch 0.010/0.005 exact,
0.041/0.035 half-way (≤ 0.06), 0.119/0.102 on the 3× grid (docs/schedule.md).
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
from morfeo_calib.schedule.tolerance import node_penalties

TRUE_ELEVATION = 60.0
BUDGET_NM = 10.0


def _node(cfg, el: float) -> dict:
    s = cfg.schedule
    pf = s.nasmyth_sign * (el - s.pfdm_reference_elevation_deg)
    return {"elevation_deg": round(el, 6), "pfdm_rotation_deg": round(pf, 6)}


@pytest.fixture(scope="module")
def nodes_store(mini_cfg, tmp_path_factory):
    """The exact node, the node half a planned spacing away and the node half a 3× spacing
    away, built once for the module."""
    cfg = mini_cfg
    step = node_grids(cfg).ho_step_deg
    nodes = {
        "exact": _node(cfg, TRUE_ELEVATION),
        "half": _node(cfg, TRUE_ELEVATION + 0.5 * step),  # half-way: both nodes as far
        "coarse": _node(cfg, TRUE_ELEVATION + 1.5 * step),  # half-way on a 3× grid
    }
    store = Store(tmp_path_factory.mktemp("nodes"))
    targets = ["command_matrix", "polc", "temporal_filters", "modal_bases"]
    run_plan(
        cfg,
        plan(cfg, default_graph(), store, targets, list(nodes.values())),
        store,
        make_executor(workers=2),
    )
    return nodes, store


def _true_geometry(cfg, nodes):
    truth = nodes["exact"]["pfdm_rotation_deg"]
    rot = Misregistration(rotation_rad=math.radians(truth))
    return runner_options(cfg, RunnerOptions(dm_misregistration={"DM2": rot, "DM1": rot}))


def _products(cfg, store, n):
    return load_products(
        cfg,
        store,
        n["elevation_deg"],
        ngs_loops=False,
        node={"pfdm_rotation_deg": n["pfdm_rotation_deg"]},
    )


@pytest.mark.heavy
def test_half_way_passes_and_a_3x_grid_fails(mini_cfg, nodes_store):
    cfg = mini_cfg
    nodes, store = nodes_store
    opt = _true_geometry(cfg, nodes)
    out = {}
    for name, n in nodes.items():
        products = _products(cfg, store, n)
        # the loop runs even where the DM interaction check fails (the 3× node), so that
        # every node has its science residual
        rep, res = validate_products(
            cfg,
            products,
            elevation_deg=TRUE_ELEVATION,
            seed=0,
            options=opt,
            loop_after_algebraic_failure=True,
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


@pytest.mark.heavy
def test_paired_science_penalty_is_within_budget_half_way_and_not_on_a_3x_grid(
    mini_cfg, nodes_store
):
    cfg = mini_cfg
    nodes, store = nodes_store
    opt = _true_geometry(cfg, nodes)
    exact = _products(cfg, store, nodes["exact"])
    others = {name: _products(cfg, store, nodes[name]) for name in ("exact", "half", "coarse")}
    pen, _, _ = node_penalties(
        cfg, exact, others, elevation_deg=TRUE_ELEVATION, seed=0, options=opt
    )
    # the pairing is exact: the exact products against themselves add nothing (to rounding)
    assert pen["exact"].penalty_nm < 1e-6
    assert pen["exact"].node_wfe_nm == pytest.approx(pen["exact"].exact_wfe_nm, rel=1e-12)
    assert pen["half"].penalty_nm < BUDGET_NM, pen["half"]
    assert pen["coarse"].penalty_nm > BUDGET_NM, pen["coarse"]
    # the mismatch grows with the node distance, and the residual difference (what the
    # quadrature measure sees) is bounded by the paired penalty (triangle inequality)
    assert pen["coarse"].penalty_nm > pen["half"].penalty_nm
    for p in pen.values():
        assert abs(p.node_wfe_nm - p.exact_wfe_nm) <= p.penalty_nm + 1e-9
