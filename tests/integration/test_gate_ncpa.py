"""The gate and the NCPA products: the algebraic ``ncpa_lut_*`` / ``ref_gain_lut_*`` checks
run by default whenever the store holds the tables; the opt-in closed-loop NCPA check
(``ncpa.validation``) reports the science-path NCPA residual uncorrected, at preset and
after the Ref loop, with the preset the RTC would load — made from the store's LUT, so
a wrong LUT in the store fails it too."""

from __future__ import annotations

import dataclasses

from morfeo_calib.config.models import NCPAValidation
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.preset import make_preset
from morfeo_calib.products.product import Dataset
from morfeo_calib.runner.gate import GateReport, GateThresholds, validate
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.ncpa_checks import gate_ncpa, head_lut_key


def _with_validation(cfg, **kw):
    v = NCPAValidation(**kw)
    return cfg.model_copy(update={"ncpa": cfg.ncpa.model_copy(update={"validation": v})})


def test_gate_reports_the_ncpa_residuals(mini_cfg, ncpa_store):
    cfg = _with_validation(mini_cfg, steps=250, ref_steps=400)
    report = validate(cfg, ncpa_store, steps=100)
    checks = {c.name: c for c in report.checks}
    assert checks["ncpa_preset_residual_ratio"].passed, checks["ncpa_preset_residual_ratio"]
    m = report.metrics["ncpa"]
    res = m["residual_nm"]
    assert set(res) == {"uncorrected", "at_preset", "after_ref", "after_ref_without_ref_offsets"}
    assert res["at_preset"] < 0.2 * res["uncorrected"] and res["after_ref"] < res["at_preset"]
    assert m["modal_offsets_from"].startswith("command_matrix")
    # the preset run is the one `ncpa preset` makes from the store's newest LUT
    key = head_lut_key(cfg, ncpa_store)
    assert m["lut_key"] == key
    lut = NCPALut.from_product(ncpa_store.read(key))
    mc = ncpa_store.read(report.products["command_matrix"])
    v = cfg.ncpa.validation
    preset = make_preset(cfg, lut, v.elevation_deg, v.derotation_deg, v.sodium_altitude_m,
                         v.asterism_rotation_deg, command_matrix=mc)  # fmt: skip
    assert m["preset_key"] == preset.key
    assert {key, mc.key} <= set(checks["ncpa_preset_residual_ratio"].products)
    # the algebraic table checks ran in the same report, and passed
    tables = [c for c in report.checks if c.name.startswith(("ncpa_lut_", "ref_gain_lut_"))]
    assert len(tables) >= 13 + 3 + 5 and all(c.passed for c in tables)
    assert report.products["ncpa_lut"] == key and "ref_gain_lut" in report.metrics
    assert "ncpa" in report.to_dict()["metrics"]
    assert mini_cfg.ncpa.validation is None  # the closed loop is opt-in


def test_closed_loop_ncpa_check_runs_the_stored_lut(mini_cfg, ncpa_store):
    """A sign-flipped LUT written under its own key: the preset the loop runs doubles the
    NCPA instead of removing it (nothing rebuilds a correct LUT behind the gate's back)."""
    cfg = _with_validation(mini_cfg, steps=80, ref_steps=50)
    products = dataclasses.replace(load_products(cfg, ncpa_store, 60.0), truth=None)
    empty = GateReport(checks=(), metrics={}, run={}, thresholds=GateThresholds())
    key = head_lut_key(cfg, ncpa_store)
    original = ncpa_store.read(key)
    good = gate_ncpa(cfg, ncpa_store, products, empty)
    ds = dict(original.datasets)
    for n in ("coefficients", "modal_offsets"):
        ds[n] = Dataset(-ds[n].data, ds[n].units, ds[n].dims)
    ncpa_store.write(dataclasses.replace(original, datasets=ds, provenance={}))
    try:
        bad = gate_ncpa(cfg, ncpa_store, products, empty)
    finally:
        ncpa_store.write(original)
    ok, ko = good.checks[0], bad.checks[0]
    assert ok.name == ko.name == "ncpa_preset_residual_ratio"
    assert ok.passed and ok.value < 0.05, ok
    assert not ko.passed and ko.value > 1.5, ko  # the preset adds the NCPA a second time
    assert bad.metrics["ncpa"]["lut_key"] == key


def test_without_a_lut_in_the_store_nothing_is_rebuilt(mini_cfg, gate_store):
    cfg = _with_validation(mini_cfg)
    products = load_products(cfg, gate_store, 60.0)
    empty = GateReport(checks=(), metrics={}, run={}, thresholds=GateThresholds())
    out = gate_ncpa(cfg, gate_store, products, empty)
    assert out.checks == () and "skipped" in out.metrics["ncpa"]


def test_the_default_build_makes_both_tables(mini_cfg, tmp_path):
    """``make run`` builds every stage (no stage list), so the gate finds and judges the
    NCPA LUT and the Ref gain table of mini without any extra configuration."""
    from morfeo_calib.pipeline.build import elevation_nodes, plan
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    items = plan(mini_cfg, default_graph(), Store(tmp_path / "s"), None,
                 elevation_nodes(mini_cfg))  # fmt: skip
    assert {"ncpa_lut", "ref_gain_lut"} <= {it.stage.name for it in items}
