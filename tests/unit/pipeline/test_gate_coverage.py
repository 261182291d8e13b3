"""Coverage as a rule (issue 29): every stage of the default graph and every registered
product type declares how the validation gate judges its products
(:class:`~morfeo_calib.products.registry.GateCoverage`), and every check-name pattern
declared for a product the RTC reads names checks that the gate really makes on mini
and that really read a product of that type (their ``products`` lists its key)."""

from __future__ import annotations

import fnmatch

import pytest

from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products import registry
from morfeo_calib.products.registry import GateCoverage
from morfeo_calib.runner.coverage import UNJUDGED


def _stage_less_types():
    written = {default_graph()[n].product for n in default_graph().names()}
    return [registry.get(n) for n in registry.names() if n not in written]


def test_every_stage_of_the_default_graph_declares_its_gate_coverage():
    g = default_graph()
    missing = [n for n in g.names() if not isinstance(g[n].gate, GateCoverage)]
    assert not missing, f"stages without a gate declaration (Stage.gate): {missing}"


def test_every_product_type_no_stage_writes_declares_its_gate_coverage():
    missing = [pt.name for pt in _stage_less_types() if not isinstance(pt.gate, GateCoverage)]
    assert not missing, f"product types without a gate declaration (ProductType.gate): {missing}"


def test_every_registered_type_is_covered_by_a_stage_or_its_own_declaration():
    g = default_graph()
    by_stage = {g[n].product for n in g.names() if g[n].gate is not None}
    own = {pt.name for pt in _stage_less_types() if pt.gate is not None}
    assert set(registry.names()) <= by_stage | own


def test_declarations_are_consistent():
    g = default_graph()
    decls = [g[n].gate for n in g.names()] + [pt.gate for pt in _stage_less_types()]
    for d in decls:
        assert d is not None and d.reason.strip()
        assert d.read_by_rtc == bool(d.checks)  # a product the RTC reads names its checks
    with pytest.raises(ValueError, match="must name its checks"):
        GateCoverage(("algebraic",), (), "no check")
    with pytest.raises(ValueError, match="excludes"):
        GateCoverage(("not_read_by_rtc", "algebraic"), ("x",), "both")
    assert GateCoverage(("closed_loop",), ("field_*",), "r").judged_by("field_residual_ratio")
    assert not fnmatch.fnmatchcase("lo_lut_111", "ref_lut_*")


def test_declared_patterns_name_checks_that_read_products_of_their_stage(full_gate_report):
    report = full_gate_report
    """Every check-name pattern declared for a stage whose products the RTC reads matches
    a check of the real run (``validate`` of every mini product, the session's
    ``full_gate_report``) that read one of that stage's products; a type no stage
    writes, when the store holds products of it, likewise."""
    g = default_graph()
    stale = []
    for name in g.names():
        gate = g[name].gate
        if gate is None or not gate.read_by_rtc:
            continue
        keys = {k for k, c in report.coverage.items() if c["stage"] == name}
        assert keys, f"mini's store holds no product of stage {name}"
        read = [c.name for c in report.checks if keys & set(c.products)]
        stale += [(name, p) for p in gate.checks if not fnmatch.filter(read, p)]
    for key, c in report.coverage.items():
        gate = registry.get(c["product"]).gate
        if c["stage"] is None and gate is not None and gate.read_by_rtc:
            read = [x.name for x in report.checks if key in x.products]
            stale += [(c["product"], p) for p in gate.checks if not fnmatch.filter(read, p)]
    assert not stale, f"declared patterns that no check of the run matches: {stale}"


def test_no_product_the_rtc_reads_is_left_unjudged(full_gate_report):
    """The rule on the real run: every product of mini's node that the RTC reads was read
    by a check its declaration names (``products_unjudged`` passes)."""
    report = full_gate_report
    bad = {
        k: c["stage"] for k, c in report.coverage.items() if c["read_by_rtc"] and not c["judged"]
    }
    assert not bad, f"unjudged products: {sorted(set(bad.values()))}"
    (c,) = [c for c in report.checks if c.name == UNJUDGED]
    assert c.passed and c.value == 0
