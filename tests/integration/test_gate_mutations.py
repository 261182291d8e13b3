"""Acceptance of the validation gate (issue 7): the mini products built by the pipeline
pass on two seeds; deliberately broken copies of them, written into a copy of the store
under the same keys, fail through the same ``validate`` code path and the CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store
from morfeo_calib.runner.gate import validate
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

ELEV = 60.0


@pytest.fixture(scope="module")
def built(gate_store):
    """Everything the gate runs, so that the mutations are judged with every loop closed
    (the session's store; mutations work on copies)."""
    return gate_store


@pytest.fixture(scope="module")
def good_reports(mini_cfg, built):
    return {seed: validate(mini_cfg, built, ELEV, seed=seed) for seed in (0, 1)}


def _mutated_store(src: Store, tmp_path, product: str, mutate) -> Store:
    """A copy of ``src`` whose ``product`` at the gate's node has ``mutate(datasets)``."""
    dst = Store(shutil.copytree(src.root, tmp_path / "mutated"))
    conds = {"elevation_deg": ELEV} if product in ("command_matrix", "polc") else {}
    p = dst.read(dst.lookup(product, conds).key)
    datasets = dict(p.datasets)
    for name, data in mutate(datasets).items():
        old = datasets[name]
        datasets[name] = Dataset(np.asarray(data, dtype=float), old.units, old.dims)
    dst.write(dataclasses.replace(p, datasets=datasets, provenance={}))
    return dst


def _lgs_blocks(cfg) -> list[tuple[int, int]]:
    """Column blocks of each LGS WFS in ``Mc`` (the runner's slope layout, same order)."""
    pm = PhysicalModel(cfg, options=RunnerOptions(duration_s=0.01, subharmonic_levels=0))
    return [
        (pm.slope_slices[w.name].start, pm.slope_slices[w.name].stop)
        for w in cfg.wfs
        if w.kind == "lgs"
    ]


@pytest.mark.parametrize("seed", [0, 1])
def test_correct_products_pass_the_gate(good_reports, seed):
    r = good_reports[seed]
    assert r.passed, r.summary()
    m = r.metrics
    assert m["field_wfe_tt_removed_nm"] < 0.85 * m["field_open_loop_wfe_tt_removed_nm"]
    assert m["field_wfe_nm"] < m["field_open_loop_wfe_nm"]  # the NGS tip-tilt loop works
    assert set(m["stroke_rms_nm"]) == {"M4", "DM2", "DM1"}
    assert m["ngs_loops"]["lo_loop"] == "products" and m["ngs_loops"]["truth_loop"]
    assert m["field_tip_tilt_nm"] < 0.7 * m["field_open_loop_tip_tilt_nm"]
    assert 0 <= m["field_strehl_std_over_mean"] < 0.5
    assert m["field_strehl_k_tt_removed_min"] <= m["field_strehl_k_tt_removed_max"]
    psd = m["modal_psd"]
    assert set(psd["dms"]) == {"M4", "DM2", "DM1"} and len(psd["frequency_hz"]) > 8
    assert all(np.all(np.asarray(v) >= 0) for v in psd["dms"].values())
    doc = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert (
        doc["passed"] is True and doc["run"]["loop_run"] and doc["run"]["plant"] == "configuration"
    )
    names = [c["name"] for c in doc["checks"]]
    assert names[0] == "mc_factors" and "field_tip_tilt_ratio" in names  # algebraic, then loop
    assert all("margin" in c and c["margin"] >= 0 for c in doc["checks"])
    # 2 loop-analysis checks per analysed loop (HO, LO tip-tilt, LO focus, Ref)
    assert sum(n.endswith(("_worst_mode_sensitivity_peak", "_unstable_modes")) for n in names) == 8


def _fails(report, *names):
    failed = {c.name for c in report.failed}
    assert not report.passed
    assert failed >= set(names), report.summary()


def test_sign_flipped_command_matrix_fails(mini_cfg, built, tmp_path):
    st = _mutated_store(built, tmp_path, "command_matrix", lambda d: {"Mc": -d["Mc"].data})
    _fails(validate(mini_cfg, st, ELEV, seed=0), "mc_factors")


def test_x_y_slope_swap_fails(mini_cfg, built, tmp_path):
    def swap(d):
        mc = d["Mc"].data.copy()
        for a, b in _lgs_blocks(mini_cfg):
            h = (b - a) // 2
            mc[:, a:b] = np.concatenate([d["Mc"].data[:, a + h : b], d["Mc"].data[:, a : a + h]], 1)
        return {"Mc": mc}

    st = _mutated_store(built, tmp_path, "command_matrix", swap)
    _fails(validate(mini_cfg, st, ELEV, seed=0), "mc_factors")


def test_two_lgs_wfs_swapped_fails(mini_cfg, built, tmp_path):
    blocks = _lgs_blocks(mini_cfg)
    (a0, a1), (b0, b1) = blocks[0], blocks[2]  # LGSWFS1 and LGSWFS3: same valid count
    assert a1 - a0 == b1 - b0

    def swap(d):
        mc = d["Mc"].data.copy()
        mc[:, a0:a1], mc[:, b0:b1] = d["Mc"].data[:, b0:b1], d["Mc"].data[:, a0:a1]
        return {"Mc": mc}

    st = _mutated_store(built, tmp_path, "command_matrix", swap)
    _fails(validate(mini_cfg, st, ELEV, seed=0), "mc_factors")


def test_gain_three_times_the_configured_one_fails(mini_cfg, built, tmp_path):
    # 3 × the configured HO integrator gain (0.75 for mini) is beyond the stability limit
    # (≈ 0.62) of an integrator with 3 frames of delay.
    g = 3.0 * mini_cfg.loops.ho.controller.gain

    def gain(d):
        num = d["ho/num"].data
        return {"ho/num": num * (g / num[0])}

    st = _mutated_store(built, tmp_path, "temporal_filters", gain)
    _fails(validate(mini_cfg, st, ELEV, seed=0), "temporal_filters_ho_response",
           "temporal_filters_ho_stability")  # fmt: skip


def test_gain_claiming_a_shorter_delay_is_simulated_on_the_configured_plant(
    mini_cfg, built, tmp_path
):
    # weakness 1: an HO gain of 0.9 claiming a 1-frame delay. The claim is rejected by the
    # algebraic checks, and the loop (run anyway) uses the configuration's 3 frames, on
    # which a gain of 0.9 diverges.
    from morfeo_calib.runner.gate import validate_products
    from morfeo_calib.runner.loop import load_products

    st = _mutated_store(built, tmp_path, "temporal_filters",
                        lambda d: {"ho/num": [0.9], "ho/delay_frames": 1.0})  # fmt: skip
    report = validate(mini_cfg, st, ELEV, seed=0)
    _fails(report, "temporal_filters_ho_delay", "temporal_filters_ho_stability")
    assert report.run["loop_run"] is False
    products = load_products(mini_cfg, st, ELEV)
    report, result = validate_products(mini_cfg, products, elevation_deg=ELEV, seed=0)
    assert report.run["delay_frames"] == 3 and result.diverged
    _fails(report, "loop_stable_frames")


def test_malformed_product_set_exits_3_naming_the_product(mini_path, built, tmp_path):
    st = _mutated_store(built, tmp_path, "command_matrix", lambda d: {"Mc": d["Mc"].data[:, :-2]})
    res = CliRunner().invoke(app, ["validate", "--config", str(mini_path), "--store", str(st.root)])
    assert res.exit_code == 3, res.output
    assert "command_matrix" in res.output and "Mc" in res.output
    assert "Traceback" not in res.output


def test_wrong_elevation_node_fails(mini_cfg, built, good_reports, tmp_path):
    # Products built for elevation 30° written under the 60° node's keys. The closed-loop
    # residual alone barely moves (+5–10 %, inside the seed spread); the interaction
    # check against the runner's own measurement at 60° rejects them (post-focal DMs).
    other = Store(tmp_path / "node30")
    items = plan(
        mini_cfg, default_graph(), other, ["command_matrix", "polc"], [{"elevation_deg": 30.0}]
    )
    run_plan(mini_cfg, items, other, make_executor(workers=2))
    wrong = {
        name: other.read(other.lookup(prod, {"elevation_deg": 30.0}).key).datasets[name].data
        for prod, name in (("command_matrix", "Mc"), ("polc", "H"), ("polc", "D_DM"))
    }
    st = _mutated_store(built, tmp_path, "command_matrix", lambda d: {"Mc": wrong["Mc"]})
    p = st.read(st.lookup("polc", {"elevation_deg": ELEV}).key)
    h = p.datasets["H"]
    st.write(
        dataclasses.replace(
            p,
            datasets={
                **p.datasets,
                "H": Dataset(wrong["H"], h.units, h.dims),
                "D_DM": Dataset(wrong["D_DM"], "rad/m", ("slope", "dm_mode")),
            },
            provenance={},
        )
    )
    report = validate(mini_cfg, st, ELEV, seed=0)
    assert not report.passed
    failed = {c.name for c in report.failed}
    assert {"dm_interaction_DM2", "dm_interaction_DM1"} <= failed, failed
    assert "mc_factors" in failed  # the 30° Mc is not what its recorded 60° factors give


def test_misregistration_stale_by_half_a_pitch_fails(mini_cfg, built):
    from morfeo_calib.runner.propagation import Misregistration as TrueMisregistration

    pitch = mini_cfg.dms[0].pitch_m
    opts = RunnerOptions(dm_misregistration={"M4": TrueMisregistration(shift_x_m=0.5 * pitch)})
    report = validate(mini_cfg, built, ELEV, seed=0, options=opts)
    assert not report.passed
    assert "dm_interaction_M4" in {c.name for c in report.failed}
    assert {c.name: c for c in report.checks}["dm_interaction_M4"].value > 0.5


def test_cli_validate_passes_and_fails_with_the_failing_check(mini_path, built, tmp_path):
    runner = CliRunner()
    rep = tmp_path / "good.json"
    args = ["validate", "--config", str(mini_path), "--store", str(built.root)]
    res = runner.invoke(app, [*args, "--seed", "1", "--steps", "300", "--report", str(rep)])
    assert res.exit_code == 0, res.output
    doc = json.loads(rep.read_text())
    assert doc["passed"] and doc["run"]["steps"] == 300 and doc["run"]["seed"] == 1
    for fig in ("strehl", "residual", "modal_psd"):  # the report's figures
        assert (tmp_path / f"good_{fig}.png").stat().st_size > 1000

    st = _mutated_store(built, tmp_path, "command_matrix", lambda d: {"Mc": -d["Mc"].data})
    bad = tmp_path / "bad.json"
    res = runner.invoke(
        app, ["validate", "--config", str(mini_path), "--store", str(st.root), "--report", str(bad)]
    )
    assert res.exit_code == 1, res.output
    assert "mc_factors" in res.output
    doc = json.loads(bad.read_text())
    assert not doc["passed"] and doc["run"]["loop_run"] is False
    assert [c["name"] for c in doc["checks"] if not c["passed"]][0] == "mc_factors"
