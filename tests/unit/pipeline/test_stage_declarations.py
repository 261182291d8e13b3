"""A stage is one declaration: its product type (datasets, units, dims, schema version)
and its configuration reads; keys depend on all of it, and a new stage touches its own
package only (discovered, its registry entry generated)."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from morfeo_calib import plugins
from morfeo_calib.errors import EXIT_STAGE_FAILED
from morfeo_calib.pipeline.build import StageFailed, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.graph import StageGraph
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.pipeline.stage import Stage, StageResult
from morfeo_calib.products import registry
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import DatasetSpec, ProductType
from morfeo_calib.products.store import Store


def _keys(cfg, store) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for it in plan(cfg, default_graph(), store):
        out.setdefault(it.stage.name, set()).add(it.key)
    return out


def test_dtype_switch_changes_the_keys_of_every_stage_that_casts_to_it(mini_cfg, tmp_path):
    """The stale cache of issue 17: ref_reconstructor and multirate_lut cast the Ref
    interaction blocks to compute.dtype; their keys must follow it."""
    store = Store(tmp_path)
    other = "float32" if mini_cfg.compute.dtype == "float64" else "float64"
    cfg2 = mini_cfg.model_copy(
        update={"compute": mini_cfg.compute.model_copy(update={"dtype": other})}
    )
    a, b = _keys(mini_cfg, store), _keys(cfg2, store)
    changed = {name for name in a if a[name] != b[name]}
    assert {"ref_reconstructor", "multirate_lut", "reconstructor", "interaction"} <= changed
    # the LO chain never casts to compute.dtype, and the modal bases do not either
    assert {"lo_reconstructor", "modal_bases", "temporal_filters"}.isdisjoint(changed)


def _toy_stage(schema_version: int, compute=None) -> Stage:
    pt = ProductType(
        "test_toy",
        schema_version,
        "toy",
        datasets=(DatasetSpec("x", "m", ("i",), "a toy vector"),),
    )

    def _compute(ctx):
        return StageResult(
            {"x": Dataset(np.arange(3.0) * ctx.cfg.telescope.diameter_m, "m", ("i",))}
        )

    return Stage("toy", pt, compute or _compute, reads=("telescope.diameter_m",))


def test_schema_version_is_part_of_the_key(mini_cfg, tmp_path):
    store = Store(tmp_path)
    k1 = plan(mini_cfg, StageGraph([_toy_stage(1)]), store)[0].key
    k1b = plan(mini_cfg, StageGraph([_toy_stage(1)]), store)[0].key
    k2 = plan(mini_cfg, StageGraph([_toy_stage(2)]), store)[0].key
    assert k1 == k1b and k1 != k2


def test_write_path_checks_the_declared_datasets(mini_cfg, tmp_path):
    def wrong_units(ctx):
        return StageResult({"x": Dataset(np.zeros(3), "rad", ("i",))})

    def undeclared(ctx):
        return StageResult(
            {"x": Dataset(np.zeros(3), "m", ("i",)), "y": Dataset(np.zeros(1), "1", ("j",))}
        )

    store = Store(tmp_path)
    registry.register(_toy_stage(1).spec)
    try:
        for fn, msg in (
            (wrong_units, "units 'rad', declared 'm'"),
            (undeclared, "'y' is not declared"),
        ):
            stage = _toy_stage(1, fn)
            items = plan(mini_cfg, StageGraph([stage]), store)
            with pytest.raises(ValueError, match=msg):
                run_plan(mini_cfg, items, store, make_executor(serial=True))
            assert store.entries() == []  # nothing written
    finally:
        registry.unregister("test_toy")


def test_undeclared_read_fails_the_stage_with_exit_code_4(mini_cfg, tmp_path):
    def sneaky(ctx):
        _ = ctx.cfg.compute.dtype  # not declared
        return StageResult({"x": Dataset(np.zeros(3), "m", ("i",))})

    store = Store(tmp_path)
    items = plan(mini_cfg, StageGraph([_toy_stage(1, sneaky)]), store)
    with pytest.raises(
        StageFailed, match=r"UndeclaredRead: stage 'toy' read configuration field 'compute'"
    ) as ei:
        run_plan(mini_cfg, items, store, make_executor(serial=True))
    assert ei.value.exit_code == EXIT_STAGE_FAILED == 4


TOY_MODULE = '''
"""A toy concept: one stage, its product type declared next to it."""
import numpy as np

from morfeo_calib.pipeline.stage import Stage, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import DatasetSpec, ProductType

TOY = ProductType(
    "toy_concept_product",
    3,
    "A toy product.",
    datasets=(DatasetSpec("w/*", "m", ("i",), "one vector per DM"),),
)


def _compute(ctx):
    d = ctx.cfg.telescope.diameter_m
    return StageResult({f"w/{dm.name}": Dataset(np.full(2, d), "m", ("i",)) for dm in ctx.cfg.dms})


STAGE = Stage("toy_concept", TOY, _compute, reads=("telescope.diameter_m", "dms.*.name"))
'''


@pytest.fixture
def toy_package(tmp_path, monkeypatch):
    """A package ``toyroot`` with one concept ``toyconcept`` whose stage.py is the toy,
    seen by the discovery in place of morfeo_calib's own concepts."""
    root = tmp_path / "toyroot"
    (root / "toyconcept").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "toyconcept" / "__init__.py").write_text("")
    (root / "toyconcept" / "stage.py").write_text(textwrap.dedent(TOY_MODULE))
    (root / "nostage").mkdir()
    (root / "nostage" / "__init__.py").write_text("")
    # the real built-in types are registered first (once per process): the discovery
    # redirected below must not become the one that loads them, or they would be missing
    # for every later test
    registry.names()
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "_ROOT", root)
    monkeypatch.setattr(plugins, "_PACKAGE", "toyroot")
    yield root
    for name in [m for m in sys.modules if m.startswith("toyroot")]:
        del sys.modules[name]
    registry.unregister("toy_concept_product")


def test_a_new_stage_touches_one_package_and_its_registry_entry_is_generated(
    toy_package, mini_cfg, tmp_path
):
    assert plugins.stage_modules() == ("toyroot.toyconcept.stage",)
    graph = default_graph()
    assert graph.names() == ["toy_concept"]
    types = {pt.name: pt for pt in registry.builtin_types()}
    assert types["toy_concept_product"].schema_version == 3
    assert types["toy_concept_product"].required_datasets == ("w/*",)
    for pt in types.values():
        registry.register(pt)
    doc = registry.products_schema()["products"]["toy_concept_product"]
    assert doc["datasets"] == [
        {
            "pattern": "w/*",
            "units": "m",
            "dims": ["i"],
            "description": "one vector per DM",
            "required": True,
        }
    ]
    store = Store(tmp_path / "st")
    report = run_plan(mini_cfg, plan(mini_cfg, graph, store), store, make_executor(serial=True))
    assert len(report.computed) == 1
    (entry,) = store.entries()
    assert entry.product == "toy_concept_product" and entry.schema_version == 3


def test_every_shipped_stage_module_is_a_concept_stage_module():
    mods = plugins.stage_modules()
    assert "morfeo_calib.pipeline.stage" not in mods
    assert {"morfeo_calib.projection.stage", "morfeo_calib.multirate.stage"} <= set(mods)
    g = default_graph()
    where = {
        st.name: mod for mod in mods for st in plugins.stages_of(__import__(mod, fromlist=["x"]))
    }
    assert (
        where["projection"]
        == where["command_matrix"]
        == where["polc"]
        == "morfeo_calib.projection.stage"
    )
    assert (
        where["degraded_command_matrix"]
        == where["virtual_to_physical"]
        == "morfeo_calib.projection.stage"
    )
    assert where["multirate_lut"] == "morfeo_calib.multirate.stage"
    assert where["reconstructor"] == where["lo_reconstructor"] == "morfeo_calib.tomography.stage"
    for name in g.names():
        assert isinstance(g[name].product_type, ProductType), name  # declared, not a bare name


def test_required_conditions_are_those_every_writing_stage_has():
    g = default_graph()
    for name in g.names():
        st = g[name]
        missing = set(st.spec.required_conditions) - set(st.conditions)
        assert not missing, f"{name} writes {st.product} without {sorted(missing)}"
    assert registry.get("reconstructor").required_conditions == ("elevation_deg",)
