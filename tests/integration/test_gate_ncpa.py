"""The gate's opt-in NCPA check (``ncpa.validation``): ``validate`` reports the
science-path NCPA residual uncorrected, at preset and after the Ref loop, and checks the
preset's ratio (off by default)."""

from __future__ import annotations

from morfeo_calib.config.models import NCPAValidation
from morfeo_calib.runner.gate import validate


def test_gate_reports_the_ncpa_residuals(mini_cfg, gate_store):
    v = NCPAValidation(steps=250, ref_steps=400)
    cfg = mini_cfg.model_copy(update={"ncpa": mini_cfg.ncpa.model_copy(update={"validation": v})})
    report = validate(cfg, gate_store, steps=100)
    checks = {c.name: c for c in report.checks}
    assert checks["ncpa_preset_residual_ratio"].passed, checks["ncpa_preset_residual_ratio"]
    res = report.metrics["ncpa"]["residual_nm"]
    assert set(res) == {"uncorrected", "at_preset", "after_ref", "after_ref_without_ref_offsets"}
    assert res["at_preset"] < 0.2 * res["uncorrected"] and res["after_ref"] < res["at_preset"]
    assert report.metrics["ncpa"]["modal_offsets_from"].startswith("command_matrix")
    assert "ncpa" in report.to_dict()["metrics"]
    assert mini_cfg.ncpa.validation is None  # off by default: the plain gate runs no NCPA check
