"""``morfeo-calib schedule plan|next|build`` on mini.yaml: a night's plan for a target at
−30° Dec, the product set at an instant, node builds, and the refusals (exit 2)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from tests.conftest import MINI, mutated_yaml

NIGHT = "2026-12-17"


def invoke(*args):
    r = CliRunner().invoke(app, [str(a) for a in args])
    return r.exit_code, r.output


def test_plan_of_a_night_at_dec_minus_30(tmp_path):
    out = tmp_path / "plan.json"
    code, text = invoke(
        "schedule", "plan", "--config", MINI, "--target", 60, -30, "--night", NIGHT,
        "--store", tmp_path / "store", "--out", out,
    )  # fmt: skip
    assert code == 0, text
    assert "Update timeline" in text and "distinct nodes" in text
    doc = json.loads(out.read_text())
    rows = doc["timeline"]
    assert {r["loop"] for r in rows} == {"ho", "lo", "ref"}
    assert doc["nodes"]["ho"] > 10 and doc["nodes"]["lo"] > 10
    ho = [r for r in rows if r["loop"] == "ho"]
    # consecutive HO nodes one grid step apart, each with its PFDM angle
    step = doc["grids"]["ho_step_deg"]
    for a, b in zip(ho, ho[1:], strict=False):
        assert (
            abs(abs(a["conditions"]["elevation_deg"] - b["conditions"]["elevation_deg"]) - step)
            < 1e-6
        )
        assert a["until"] == b["needed"]
    assert all(r["conditions"]["pfdm_rotation_deg"] == pytest.approx(
        r["conditions"]["elevation_deg"] - 90.0) for r in ho)  # fmt: skip
    assert all(not r["in_store"] for r in rows)  # nothing built yet
    assert set(ho[0]["keys"]) >= {"interaction", "virtual_to_physical", "command_matrix", "polc"}
    lo = [r for r in rows if r["loop"] == "lo"]
    assert set(lo[0]["keys"]) == {"lo_reconstructor", "multirate_lut", "modal_bases"}
    assert len(lo[0]["keys"]["multirate_lut"]) == 7


def test_next_gives_one_node_per_loop_and_its_expiry(tmp_path):
    out = tmp_path / "next.json"
    code, text = invoke(
        "schedule", "next", "--config", MINI, "--target", 60, -30,
        "--time", "2026-12-18T03:00:00", "--store", tmp_path / "s", "--out", out,
    )  # fmt: skip
    assert code == 0, text
    doc = json.loads(out.read_text())
    assert set(doc["loops"]) == {"ho", "lo", "ref"}
    assert doc["expires_in_s"] == min(v["expires_in_s"] for v in doc["loops"].values())
    assert 0 < doc["expires_in_s"] < 3600
    assert "expires at" in text


def test_json_prints_the_document_alone_and_sexagesimal_targets_equal_degrees(tmp_path):
    """``--json`` means one thing across commands: the document on stdout, nothing else;
    ``--target`` reads decimal degrees or sexagesimal (RA in hours), times carry ``Z``."""
    base = ("schedule", "next", "--config", MINI, "--time", "2026-12-18T03:00:00Z",
            "--store", tmp_path / "s", "--json")  # fmt: skip
    code, text = invoke(*base, "--target", 60, -30)
    assert code == 0, text
    doc = json.loads(text)  # stdout is the JSON document alone
    assert doc["time"] == "2026-12-18T03:00:00Z"
    assert all(v["expires"].endswith("Z") for v in doc["loops"].values())
    code, text2 = invoke(*base, "--target", "04:00:00", "-30:00:00")
    assert code == 0, text2
    sexa = json.loads(text2)
    assert sexa["target"]["ra_deg"] == pytest.approx(60.0, abs=1e-9)
    assert sexa["target"]["dec_deg"] == pytest.approx(-30.0, abs=1e-9)
    assert sexa["loops"] == doc["loops"]
    code, text3 = invoke(*base, "--target", "4h00m00s", "-30d00m00s")
    assert code == 0 and json.loads(text3)["loops"] == doc["loops"]


@pytest.mark.parametrize("target", [("24:00:00", "0"), ("10:61:00", "0"), ("abc", "0"),
                                    ("nan", "0"), ("1", "-90:00:01")])  # fmt: skip
def test_unreadable_or_out_of_range_targets_are_refused(tmp_path, target):
    code, text = invoke("schedule", "next", "--config", MINI, "--time", "2026-12-18T03:00:00",
                        "--store", tmp_path / "s", "--target", *target)  # fmt: skip
    assert code == 2, text
    assert "error:" in text and "--target" in text and "Traceback" not in text


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--target", 60, 85), "never rises above"),
        (("--target", 400, 0), "RA must be in"),
        (("--target", 60, -30, "--start", "2026-12-18T05:00", "--end", "2026-12-18T04:00"),
         "not after"),
        (("--target", 60, -30, "--start", "2026-12-19T06:00"), "outside the night"),
    ],
)  # fmt: skip
def test_plan_refusals_are_one_line_exit_2(tmp_path, args, message):
    code, text = invoke(
        "schedule", "plan", "--config", MINI, "--night", NIGHT, "--store", tmp_path, *args
    )
    assert code == 2, text
    assert message in text and "Traceback" not in text
    assert len([ln for ln in text.splitlines() if ln.strip()]) == 1


def _config(tmp_path, mutate):
    p = tmp_path / "cfg.yaml"
    p.write_text(mutated_yaml(MINI, mutate))
    return p


def test_a_night_without_darkness_is_refused(tmp_path):
    cfg = _config(tmp_path, lambda d: d["site"].update(latitude_deg=70.0))
    code, text = invoke(
        "schedule", "plan", "--config", cfg, "--target", 60, 60, "--night", "2026-06-21",
        "--store", tmp_path,
    )  # fmt: skip
    assert code == 2 and "no darkness" in text, text


def test_a_node_grid_coarser_than_the_threshold_is_refused(tmp_path):
    cfg = _config(tmp_path, lambda d: d.setdefault("schedule", {}).update(ho_node_step_deg=5.0))
    code, text = invoke(
        "schedule", "plan", "--config", cfg, "--target", 60, -30, "--night", NIGHT,
        "--store", tmp_path,
    )  # fmt: skip
    assert code == 2 and "schedule.ho_node_step_deg = 5° is coarser" in text, text
    cfg = _config(tmp_path, lambda d: d.setdefault("schedule", {}).update(lo_node_step_deg=2.0))
    code, text = invoke(
        "schedule", "next", "--config", cfg, "--target", 60, -30,
        "--time", "2026-12-18T03:00", "--store", tmp_path,
    )  # fmt: skip
    assert code == 2 and "lo_node_step_deg" in text, text


@pytest.mark.slow
def test_build_makes_the_missing_ho_nodes_once(tmp_path):
    store = tmp_path / "store"
    window = ("--start", "2026-12-18T03:00", "--end", "2026-12-18T03:08")
    args = ("schedule", "build", "--config", MINI, "--target", 60, -30, "--night", NIGHT,
            "--store", store, *window)  # fmt: skip
    code, text = invoke(*args)
    assert code == 0, text
    assert "HO: 2 nodes, 2 to build" in text, text
    code, text = invoke(*args)
    assert code == 0 and "0 built" in text, text
    out = tmp_path / "plan.json"
    code, text = invoke(
        "schedule", "plan", "--config", MINI, "--target", 60, -30, "--night", NIGHT,
        "--store", store, "--out", out, *window,
    )  # fmt: skip
    rows = json.loads(out.read_text())["timeline"]
    assert all(r["in_store"] for r in rows if r["loop"] == "ho")
    assert not any(r["in_store"] for r in rows if r["loop"] == "lo")
    # the two nodes share every fixed-frame product and differ in the DM chain
    a, b = (r["keys"] for r in rows if r["loop"] == "ho")
    for stage in ("modal_bases", "projection"):
        assert a[stage] == b[stage]
    for stage in ("interaction", "virtual_to_physical", "command_matrix", "polc"):
        assert a[stage] != b[stage]


def test_next_refuses_a_target_below_the_horizon_limit(tmp_path):
    code, text = invoke(
        "schedule", "next", "--config", MINI, "--target", 60, -30,
        "--time", "2026-12-18T16:00:00", "--store", tmp_path,
    )  # fmt: skip
    assert code == 2 and "below the horizon limit" in text, text


def test_plan_png_draws_the_timeline_and_refuses_unknown_formats(tmp_path):
    pytest.importorskip("matplotlib")
    args = ("schedule", "plan", "--config", MINI, "--target", 60, -30, "--night", NIGHT,
            "--store", tmp_path / "s")  # fmt: skip
    png = tmp_path / "fig" / "timeline.png"
    code, text = invoke(*args, "--png", png)
    assert code == 0, text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(png.parent.glob("*.tmp*"))
    code, text = invoke(*args, "--png", tmp_path / "timeline.xyz")
    assert code == 2 and "error:" in text and "--png" in text
    assert not (tmp_path / "timeline.xyz").exists()
