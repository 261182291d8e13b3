"""The ``validation`` section of the configuration drives the gate end to end: a tightened
threshold fails the correct mini products through ``morfeo-calib validate`` (exit 1, the
check named), and a true M4 shift of half a pitch set in the configuration reaches the
runner (``dm_interaction_M4`` fails, as with explicit ``RunnerOptions`` in
``test_gate_mutations``). The built mini store is that module's fixture."""

from __future__ import annotations

import json

import yaml
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from morfeo_calib.config import parse_config
from morfeo_calib.runner.gate import validate
from morfeo_calib.runner.physical_model import RunnerOptions
from morfeo_calib.runner.propagation import Misregistration
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_gate_mutations import ELEV, built  # noqa: F401  (fixture)


def _write(tmp_path, validation: dict):
    text = mutated_yaml(MINI, lambda d: d.update(validation=validation))
    path = tmp_path / "mini_validation.yaml"
    path.write_text(text)
    return path, parse_config(text, str(path))


def test_cli_tightened_config_threshold_fails_the_correct_products(built, tmp_path):  # noqa: F811
    # Correct products at 60°: residual ratio 0.44 – 0.58 (gate docstring); 0.2 fails.
    path, _ = _write(tmp_path, {"steps": 150, "max_field_residual_ratio": 0.2})
    rep = tmp_path / "tight.json"
    args = ["validate", "--config", str(path), "--store", str(built.root)]
    res = CliRunner().invoke(app, [*args, "--elevation", str(ELEV), "--report", str(rep)])
    assert res.exit_code == 1, res.output
    assert "field_residual_ratio_tt_removed" in res.output
    doc = json.loads(rep.read_text())
    failed = [c["name"] for c in doc["checks"] if not c["passed"]]
    assert failed == ["field_residual_ratio_tt_removed"], failed
    check = next(c for c in doc["checks"] if c["name"] == "field_residual_ratio_tt_removed")
    assert check["threshold"] == 0.2
    assert doc["thresholds"]["max_field_residual_ratio"] == 0.2
    assert doc["run"]["steps"] == 150  # validation.steps

    # --steps overrides the configuration's run length.
    res = CliRunner().invoke(
        app, [*args, "--elevation", str(ELEV), "--steps", "120", "--report", str(rep)]
    )
    assert res.exit_code == 1, res.output
    assert json.loads(rep.read_text())["run"]["steps"] == 120


def test_config_true_m4_shift_reaches_the_runner(built, tmp_path):  # noqa: F811
    pitch = yaml.safe_load(MINI.read_text())["dms"][0]["pitch_m"]
    _, cfg = _write(
        tmp_path, {"steps": 60, "true_dm_misregistration": {"M4": {"shift_x_m": 0.5 * pitch}}}
    )
    report = validate(cfg, built, ELEV, seed=0)
    checks = {c.name: c for c in report.checks}
    assert not checks["dm_interaction_M4"].passed
    assert checks["dm_interaction_M4"].value > 0.5  # 0.77 with explicit options
    assert checks["dm_interaction_DM2"].passed and checks["dm_interaction_DM1"].passed
    assert report.to_dict()["run"]["true_dm_misregistration"]["M4"]["shift_x_m"] == 0.5 * pitch

    # Explicit options still win: M4 placed nominally passes the interaction check.
    nominal = RunnerOptions(dm_misregistration={"M4": Misregistration()})
    report = validate(cfg, built, ELEV, seed=0, options=nominal)
    assert {c.name: c for c in report.checks}["dm_interaction_M4"].value < 0.06
