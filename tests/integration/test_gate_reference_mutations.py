"""Weakness 3 of issue 18: products that close a stable loop but perform worse than they
should (a reconstructor with fewer layers, a Cn² profile with its layers permuted) are
rejected by the paired reference's model check — the
runner's own MMSE (runner/mmse_reference.py) — with the algebraic checks left out (the
mutated chain is rebuilt consistently by the pipeline from a mutated configuration, so
its factors agree). (The HO gain ten times too low is rejected by the algebraic
``temporal_filters_ho_response``; its closed-loop reference ratio, 1.21 and 1.69 on seeds
0 and 1 at 60° against 1.02 and 1.10 for the correct products, is inside the range
correct products reach at 30°, 1.28: no fixed threshold separates it.) ``heavy``: each
mutation rebuilds the HO chain (~1 min) and runs the gate's loop."""

from __future__ import annotations

import dataclasses

import pytest

from morfeo_calib.config import parse_config
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.gate import runner_options, validate_products
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.physical_model import RunnerOptions
from tests.conftest import MINI, mutated_yaml

ELEV = 60.0


def _fewer_layers(d):
    d["reconstruction"] = [d["reconstruction"][0], d["reconstruction"][2]]


def _cn2_permuted(d):
    d["atmosphere"]["cn2_fractions"] = list(reversed(d["atmosphere"]["cn2_fractions"]))


def _rebuilt_ho_chain(mutate, tmp_path):
    cfg = parse_config(mutated_yaml(MINI, mutate), "mini.yaml")
    st = Store(tmp_path / "mutated")
    items = plan(cfg, default_graph(), st, ["command_matrix", "polc"], [{"elevation_deg": ELEV}])
    run_plan(cfg, items, st, make_executor(workers=2))
    cm = st.read(st.lookup("command_matrix", {"elevation_deg": ELEV}).key)
    pe = st.read(st.lookup("polc", {"elevation_deg": ELEV}).key)
    return {"mc": cm.datasets["Mc"].data, "h": pe.datasets["H"].data,
            "d_dm": pe.datasets["D_DM"].data}  # fmt: skip


@pytest.mark.heavy
@pytest.mark.parametrize(
    ("name", "mutate"), [("fewer_layers", _fewer_layers), ("cn2_permuted", _cn2_permuted)]
)
def test_a_worse_reconstructor_is_rejected_by_the_reference(
    mini_cfg, gate_store, tmp_path, name, mutate
):
    good = load_products(mini_cfg, gate_store, ELEV)
    bad = dataclasses.replace(good, **_rebuilt_ho_chain(mutate, tmp_path))
    opt = runner_options(mini_cfg, RunnerOptions())
    report, _ = validate_products(mini_cfg, bad, elevation_deg=ELEV, seed=0, options=opt)
    failed = {c.name for c in report.failed}
    assert "reference_model_residual_ratio" in failed, (name, report.summary())
