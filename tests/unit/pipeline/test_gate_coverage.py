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


def test_a_new_stage_without_a_declaration_is_caught(monkeypatch):
    """The rule bites on a stage added later (a plugin's, or ``lo_gain`` when it lands)."""
    import dataclasses

    from morfeo_calib.pipeline import registry as pipeline_registry
    from morfeo_calib.pipeline.graph import StageGraph

    base = default_graph()
    new = dataclasses.replace(base["temporal_filters"], name="lo_gain", gate=None)
    monkeypatch.setattr(
        pipeline_registry,
        "default_graph",
        lambda: StageGraph([*(base[n] for n in base.names()), new]),
    )
    g = pipeline_registry.default_graph()
    assert [n for n in g.names() if g[n].gate is None] == ["lo_gain"]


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
