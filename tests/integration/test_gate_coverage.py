"""The gate judges every product the RTC reads (issue 29): every check names the
products it read, ``validate`` reports per product of the node the checks that judged
it, a product the RTC reads that no declared check read fails ``products_unjudged`` —
also for a product type added later — and the LO / Ref look-up-table checks read the
``multirate_lut`` entries the RTC applies, the all-valid one included.

One gate run on every mini product (the session's ``full_gate_report``; the rule that
every declared pattern names real checks and that nothing is left unjudged is
tests/unit/pipeline/test_gate_coverage.py); the LUT mutations are rewritten under the
entries' own keys with valid checksums and rejected by the algebraic checks (the loop
is then not run).
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store
from morfeo_calib.runner.coverage import UNJUDGED
from morfeo_calib.runner.gate import validate, with_coverage
from morfeo_calib.runner.loop import load_products

ELEV = 60.0  # mini's own elevation (zenith 30°): the node gate_store holds
ALL, ONE_MISSING = (True, True, True), (True, True, False)


@pytest.fixture(scope="module")
def full_store(full_gate_store):
    return full_gate_store


@pytest.fixture(scope="module")
def report(full_gate_report):
    return full_gate_report


def _entry(store, loop, validity):
    (e,) = [
        e
        for e in store.entries("multirate_lut")
        if e.conditions["loop"] == loop and e.conditions["validity"] == list(validity)
    ]
    return e


def test_every_check_lists_the_stored_products_it_read(report, full_store):
    assert report.run["loop_run"]
    for c in report.checks:
        if c.name == UNJUDGED:
            continue
        assert c.products, f"check {c.name} names no product"
        assert all(full_store.has(k) for k in c.products), c.name
    by_name = {c.name: c for c in report.checks}
    # each LUT check reads its own multirate_lut entry (the all-valid one included)
    for loop, name in (("lo", "lo_lut_{}"), ("ref", "ref_lut_{}_gain")):
        for v in (ALL, ONE_MISSING):
            lab = "".join("1" if x else "0" for x in v)
            assert _entry(full_store, loop, v).key in by_name[name.format(lab)].products
    mc = full_store.lookup("command_matrix", {"elevation_deg": ELEV}).key
    assert mc in by_name["mc_factors"].products and mc in by_name["field_tip_tilt_ratio"].products


def test_the_coverage_section_lists_every_product_of_the_node(report, full_store):
    """The store holds one build of mini's node: every product in it is listed, with its
    type and the checks that read it (JSON report and text output)."""
    cov = report.coverage
    assert set(cov) == {e.key for e in full_store.entries()}
    for e in full_store.entries():
        assert cov[e.key]["product"] == e.product
        names = [c.name for c in report.checks if e.key in c.products and c.name != UNJUDGED]
        assert cov[e.key]["checks"] == names
    doc = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert doc["coverage"] == json.loads(json.dumps(cov))
    from morfeo_calib.cli.common import console
    from morfeo_calib.cli.validate_cmd import print_coverage

    with console.capture() as cap:
        print_coverage(report)
    text = cap.get()
    mc = full_store.lookup("command_matrix", {"elevation_deg": ELEV}).key
    assert mc[:12] in text and "mc_factors" in text and "not read by the RTC" in text


def test_a_new_product_type_cannot_escape(mini_cfg, full_store, report, tmp_path, monkeypatch):
    """Two stages added to the graph (``lo_gain``, declared closed-loop, and ``avc``,
    declared nowhere) and built: both are unjudged until a check of a declared name
    reads the declared one; the undeclared one stays unjudged."""
    from morfeo_calib.pipeline import registry as pipeline_registry
    from morfeo_calib.pipeline.graph import StageGraph
    from morfeo_calib.pipeline.stage import Stage, StageResult
    from morfeo_calib.products import registry
    from morfeo_calib.products.registry import DatasetSpec, GateCoverage, ProductType
    from morfeo_calib.runner.checks import check

    def compute(ctx):
        return StageResult({"gain": Dataset(np.full(2, 0.5), "1", ("mode",))})

    def stage(name, gate):
        pt = ProductType(name, 1, "test", datasets=(DatasetSpec("gain", "1", ("mode",)),))
        registry.register(pt)
        return Stage(name, pt, compute, reads=("loops.lo",), gate=gate)

    try:
        lo_gain = stage("lo_gain", GateCoverage(("closed_loop",), ("lo_gain_*",), "test"))
        avc = stage("avc", None)
        base = default_graph()
        graph = StageGraph([*(base[n] for n in base.names()), lo_gain, avc])
        monkeypatch.setattr(pipeline_registry, "default_graph", lambda: graph)
        store = Store(shutil.copytree(full_store.root, tmp_path / "s"))
        items = plan(mini_cfg, graph, store, ["lo_gain", "avc"], elevation_nodes(mini_cfg))
        run_plan(mini_cfg, items, store, make_executor(workers=1))
        new = {e.product: e.key for e in store.entries() if e.product in ("lo_gain", "avc")}
        checks = tuple(c for c in report.checks if c.name != UNJUDGED)
        out = with_coverage(mini_cfg, store, ELEV, dataclasses.replace(report, checks=checks))
        (c,) = [c for c in out.checks if c.name == UNJUDGED]
        assert not c.passed and set(new.values()) <= set(c.products)
        assert out.coverage[new["lo_gain"]]["kinds"] == ["closed_loop"]
        assert out.coverage[new["avc"]]["kinds"] == []
        # read by a check of another name: still unjudged; by a declared one: judged
        other = check("field_residual_ratio_tt_removed", 0.5, 0.85, "<=", products=[new["lo_gain"]])
        named = check("lo_gain_closed_loop_ratio", 0.5, 1.0, "<=", products=new.values())
        for extra, judged in ((other, False), (named, True)):
            r = dataclasses.replace(report, checks=checks + (extra,))
            out = with_coverage(mini_cfg, store, ELEV, r)
            (c,) = [c for c in out.checks if c.name == UNJUDGED]
            assert (new["lo_gain"] not in c.products) is judged
            assert new["avc"] in c.products  # no declaration: never judged
    finally:
        registry.unregister("lo_gain")
        registry.unregister("avc")


def _mutated_lut(src: Store, tmp_path, loop, validity, mutate) -> tuple[Store, str]:
    """A copy of ``src`` whose ``multirate_lut`` entry of (loop, validity) has
    ``R ← mutate(R)``, rewritten under its own key (checksums valid)."""
    dst = Store(shutil.copytree(src.root, tmp_path / "mutated"))
    e = _entry(dst, loop, validity)
    p = dst.read(e.key)
    datasets = dict(p.datasets)
    old = datasets["R"]
    datasets["R"] = Dataset(np.asarray(mutate(np.asarray(old.data)), float), old.units, old.dims)
    dst.write(dataclasses.replace(p, datasets=datasets, provenance={}))
    dst.read(e.key)  # verified: the checksums are valid
    return dst, e.key


@pytest.mark.parametrize(
    ("loop", "validity", "mutate", "check_name"),
    [
        ("lo", ALL, np.negative, "lo_lut_111"),
        ("ref", ALL, np.negative, "ref_lut_111_sign"),
        ("lo", ONE_MISSING, lambda r: 2.0 * r, "lo_lut_110"),
        ("ref", ONE_MISSING, lambda r: 2.0 * r, "ref_lut_110_gain"),
    ],
    ids=["lo-111-sign", "ref-111-sign", "lo-110-x2", "ref-110-x2"],
)
def test_a_mutated_lut_entry_fails_the_gate(
    mini_cfg, gate_store, tmp_path, loop, validity, mutate, check_name
):
    """The entry the RTC applies is the one judged: the reconstructors' copies of the
    all-valid matrix are left correct, and the gate still fails, on that entry's check."""
    good = np.asarray(gate_store.read(_entry(gate_store, loop, validity).key).datasets["R"].data)
    store, key = _mutated_lut(gate_store, tmp_path, loop, validity, mutate)
    loaded = load_products(mini_cfg, store, ELEV)  # what the loop would apply
    sub = loaded.lo if loop == "lo" else loaded.truth
    assert sub is not None
    np.testing.assert_allclose(sub.matrices[validity], mutate(good))
    r = validate(mini_cfg, store, ELEV, seed=0)
    failed = {c.name: c for c in r.failed}
    assert not r.passed and check_name in failed, r.summary()
    assert key in failed[check_name].products
