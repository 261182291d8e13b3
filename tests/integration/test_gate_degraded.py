"""With one LGS missing, the degraded command matrix keeps the loop stable on the
independent physical model (that LGS's WFS delivering zero slopes throughout)."""

from __future__ import annotations

import pytest

from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.gate import GateThresholds, validate_products
from morfeo_calib.runner.loop import load_products


@pytest.mark.slow
def test_one_lgs_missing_keeps_the_loop_stable(mini_cfg, tmp_path):
    store = Store(tmp_path)
    targets = ["degraded_command_matrix", "modal_bases", "temporal_filters"]
    items = plan(mini_cfg, default_graph(), store, targets, elevation_nodes(mini_cfg))
    keep = [
        it
        for it in items
        if it.stage.name != "degraded_command_matrix"
        or it.conditions["lgs_validity"] == [False, True, True, True, True, True]
    ]
    run_plan(mini_cfg, keep, store, make_executor(workers=2))
    products = load_products(mini_cfg, store, 60.0, [False, True, True, True, True, True])
    report, result = validate_products(
        mini_cfg,
        products,
        elevation_deg=60.0,
        seed=0,
        thresholds=GateThresholds(steps=400),
        inhibited=("LGSWFS1",),
    )
    checks = {c.name: c for c in report.checks}
    assert not result.diverged
    assert checks["loop_stable_frames"].passed
    assert checks["command_growth"].passed and checks["residual_growth"].passed
    # It still corrects: well below the open loop, if not as well as with six LGS.
    assert checks["field_residual_ratio_tt_removed"].value < 0.85
