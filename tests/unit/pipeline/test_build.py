"""Stage graph, keys and incremental builds, on small stages defined here."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.errors import MorfeoError
from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.graph import StageGraph, UnknownStageError
from morfeo_calib.pipeline.keys import config_slice, stage_key
from morfeo_calib.pipeline.stage import Stage, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import ProductType, register, unregister
from morfeo_calib.products.store import Store

CALLS: list[str] = []


def _pupil(ctx):
    CALLS.append("pupil")
    d = ctx.cfg.telescope.diameter_m
    return StageResult({"diameter": Dataset(np.asarray(d), "m", ())})


def _lgs(ctx):
    CALLS.append("lgs")
    rng = 90e3 / np.cos(np.radians(90 - ctx.conditions["elevation_deg"]))
    return StageResult({"range": Dataset(np.asarray(rng), "m", ())})


def _blocks(ctx):
    CALLS.append("blocks")
    d = float(ctx.input_array("pupil", "diameter"))
    h = float(ctx.input_array("lgs", "range"))
    out = ctx.map(lambda k: np.full(3, d * k / h), range(4))
    return StageResult({"blocks": Dataset(np.stack(out), "1", ("block", "i"))})


def _stages():
    return StageGraph(
        [
            Stage("pupil", "test_pupil", _pupil, reads=("telescope.diameter_m",)),
            Stage(
                "lgs",
                "test_lgs",
                _lgs,
                reads=("lgs.sodium_altitude_m",),
                conditions=("elevation_deg",),
            ),
            Stage(
                "blocks",
                "test_blocks",
                _blocks,
                reads=("lgs.radius_arcsec",),
                inputs=("pupil", "lgs"),
                conditions=("elevation_deg",),
            ),
        ]
    )


@pytest.fixture(autouse=True)
def _types():
    for name in ("test_pupil", "test_lgs", "test_blocks"):
        register(ProductType(name, 1, "pipeline test"))
    CALLS.clear()
    yield
    for name in ("test_pupil", "test_lgs", "test_blocks"):
        unregister(name)


def build(cfg, store, nodes=None, targets=None):
    items = plan(cfg, _stages(), store, targets, nodes or [{"elevation_deg": 60.0}])
    return run_plan(cfg, items, store, make_executor(workers=2))


def test_order_puts_inputs_first_and_closes_over_dependencies():
    g = _stages()
    assert [s.name for s in g.order()] == ["pupil", "lgs", "blocks"]
    assert [s.name for s in g.order(["blocks"])] == ["pupil", "lgs", "blocks"]
    assert [s.name for s in g.order(["lgs"])] == ["lgs"]
    with pytest.raises(UnknownStageError, match="known stages: pupil, lgs, blocks"):
        g.order(["nope"])


def test_cycle_detected():
    f = _pupil
    g = StageGraph(
        [
            Stage("a", "x", f, reads=("name",), inputs=("b",)),
            Stage("b", "x", f, reads=("name",), inputs=("a",)),
        ]
    )
    with pytest.raises(ValueError, match="cycle"):
        g.order()


def test_building_twice_computes_nothing(mini_cfg, tmp_path):
    store = Store(tmp_path)
    r1 = build(mini_cfg, store)
    assert sorted(CALLS) == ["blocks", "lgs", "pupil"] and len(r1.computed) == 3
    CALLS.clear()
    r2 = build(mini_cfg, store)
    assert CALLS == [] and len(r2.cached) == 3 and r2.computed == []


def test_one_field_rebuilds_exactly_its_readers_and_descendants(mini_cfg, tmp_path):
    store = Store(tmp_path)
    build(mini_cfg, store)
    CALLS.clear()
    # lgs.radius_arcsec is read by "blocks" only.
    cfg2 = mini_cfg.model_copy(
        update={"lgs": mini_cfg.lgs.model_copy(update={"radius_arcsec": 40.0})}
    )
    build(cfg2, store)
    assert CALLS == ["blocks"]
    CALLS.clear()
    # The sodium altitude is read by "lgs"; "blocks" consumes it and rebuilds too.
    cfg3 = mini_cfg.model_copy(
        update={"lgs": mini_cfg.lgs.model_copy(update={"sodium_altitude_m": 95e3})}
    )
    build(cfg3, store)
    assert CALLS == ["lgs", "blocks"]
    CALLS.clear()
    # A field nobody reads changes nothing.
    build(mini_cfg.model_copy(update={"description": "other words"}), store)
    assert CALLS == []


def test_conditions_only_key_the_stages_that_use_them(mini_cfg, tmp_path):
    store = Store(tmp_path)
    nodes = elevation_nodes(mini_cfg, grid="40:60:10")
    assert [n["elevation_deg"] for n in nodes] == [40.0, 50.0, 60.0]
    items = plan(mini_cfg, _stages(), store, None, nodes)
    # pupil is independent of elevation: planned once; lgs and blocks once per node.
    assert [it.stage.name for it in items].count("pupil") == 1
    assert [it.stage.name for it in items].count("blocks") == 3
    run_plan(mini_cfg, items, store, make_executor(workers=1))
    entry = store.lookup("test_blocks", {"elevation_deg": 50.0})
    prod = store.read(entry.key)
    expect = 8.0 / (90e3 / np.cos(np.radians(40.0)))
    np.testing.assert_allclose(prod.datasets["blocks"].data[1], expect)
    assert prod.inputs["pupil"] == items[0].key
    assert prod.conditions == {"elevation_deg": 50.0}
    assert prod.config_slice == {"lgs.radius_arcsec": 45.0}


def test_dask_local_and_serial_agree(mini_cfg, tmp_path):
    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    items = plan(mini_cfg, _stages(), a, None, [{"elevation_deg": 70.0}])
    run_plan(mini_cfg, items, a, make_executor(workers=2))
    items = plan(mini_cfg, _stages(), b, None, [{"elevation_deg": 70.0}])
    run_plan(mini_cfg, items, b, make_executor(serial=True))
    ka = {e.key: e.datasets for e in a.entries()}
    kb = {e.key: e.datasets for e in b.entries()}
    assert ka == kb  # same keys, identical dataset checksums


def test_key_depends_on_everything_declared():
    base = stage_key("s", 1, {"a": 1}, {"x": "k"}, {"elevation_deg": 60.0}, schema_version=1)
    assert base == stage_key(
        "s", 1, {"a": 1}, {"x": "k"}, {"elevation_deg": 60.0}, schema_version=1
    )
    assert base != stage_key(
        "s", 2, {"a": 1}, {"x": "k"}, {"elevation_deg": 60.0}, schema_version=1
    )
    assert base != stage_key(
        "s", 1, {"a": 2}, {"x": "k"}, {"elevation_deg": 60.0}, schema_version=1
    )
    assert base != stage_key(
        "s", 1, {"a": 1}, {"x": "j"}, {"elevation_deg": 60.0}, schema_version=1
    )
    assert base != stage_key(
        "s", 1, {"a": 1}, {"x": "k"}, {"elevation_deg": 61.0}, schema_version=1
    )
    assert base != stage_key(
        "t", 1, {"a": 1}, {"x": "k"}, {"elevation_deg": 60.0}, schema_version=1
    )


def test_config_slice_reads_dotted_paths(mini_cfg):
    s = config_slice(mini_cfg, ["telescope.diameter_m", "lgs"])
    assert s["telescope.diameter_m"] == 8.0 and s["lgs"]["radius_arcsec"] == 45.0
    with pytest.raises(KeyError, match="no field"):
        config_slice(mini_cfg, ["telescope.nope"])


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"grid": "60:40:10"}, "STOP"),
        ({"grid": "a:b"}, "START:STOP:STEP"),
        ({"elevation": 5.0}, "outside"),
        ({"elevation": 50.0, "grid": "40:60:10"}, "not both"),
    ],
)
def test_bad_elevations_are_user_errors(mini_cfg, kwargs, words):
    with pytest.raises(MorfeoError, match=words):
        elevation_nodes(mini_cfg, **kwargs)


def test_default_node_is_the_configured_elevation(mini_cfg):
    assert elevation_nodes(mini_cfg) == [{"elevation_deg": 60.0}]


def test_failing_stage_writes_nothing(mini_cfg, tmp_path):
    def boom(ctx):
        raise np.linalg.LinAlgError("matrix is singular")

    g = StageGraph([Stage("boom", "test_pupil", boom, reads=("name",))])
    store = Store(tmp_path)
    items = plan(mini_cfg, g, store)
    with pytest.raises(MorfeoError, match="stage 'boom' failed.*singular") as ei:
        run_plan(mini_cfg, items, store, make_executor(serial=True))
    assert ei.value.exit_code == 4  # README: "a stage failed"
    assert store.entries() == []


def test_memory_budget_names_the_stage_and_the_figures(mini_cfg, tmp_path):
    from morfeo_calib.pipeline.build import check_memory

    items = plan(mini_cfg, _stages(), Store(tmp_path), None, [{"elevation_deg": 60.0}])
    from morfeo_calib.pipeline.stage import Estimate

    items[-1].estimate = Estimate(memory_bytes=2**20, flops=0)
    check_memory(mini_cfg, items)  # 1 MiB fits the machine
    cfg = mini_cfg.model_copy(
        update={"compute": mini_cfg.compute.model_copy(update={"memory_limit_gib": 1e-12})}
    )
    with pytest.raises(MorfeoError, match=r"stage '\w+' .* GiB, more than the memory budget") as ei:
        check_memory(cfg, items)
    assert ei.value.exit_code == 2 and "compute.memory_limit_gib" in str(ei.value)
    for it in items:
        it.cached = True
    check_memory(cfg, items)  # nothing to build: nothing to refuse


def test_fan_out_writes_one_product_per_variant(mini_cfg, tmp_path):
    def one(ctx):
        v = np.asarray(ctx.conditions["validity"], dtype=bool)
        return StageResult({"v": Dataset(v, "1", ("sensor",))})

    fan = Stage(
        "fan",
        "test_pupil",
        one,
        reads=("ngs",),
        conditions=("validity",),
        variants=lambda cfg: [
            {"validity": [a, b]} for a in (True, False) for b in (True, False) if a or b
        ],
    )
    store = Store(tmp_path)
    items = plan(mini_cfg, StageGraph([fan]), store)
    assert len({it.key for it in items}) == 3
    run_plan(mini_cfg, items, store, make_executor(serial=True))
    e = store.lookup("test_pupil", {"validity": [False, True]})
    assert store.read(e.key).datasets["v"].data.tolist() == [False, True]
    reader = Stage("reader", "test_lgs", _pupil, reads=("name",), inputs=("fan",))
    with pytest.raises(ValueError, match="fan-out"):
        plan(mini_cfg, StageGraph([fan, reader]), store)


def test_fan_out_feeds_a_fan_out_over_the_same_variants(mini_cfg, tmp_path):
    def patterns(cfg):
        return [{"validity": [a, b]} for a in (True, False) for b in (True, False) if a or b]

    def first(ctx):
        v = np.asarray(ctx.conditions["validity"], dtype=float)
        return StageResult({"v": Dataset(v, "1", ("sensor",))})

    def second(ctx):  # must see the producer's product of its own variant
        v = ctx.input_array("first", "v")
        assert v.tolist() == [float(x) for x in ctx.conditions["validity"]]
        return StageResult({"w": Dataset(2 * v, "1", ("sensor",))})

    kw = dict(reads=("ngs",), conditions=("validity",), variants=patterns)
    a = Stage("first", "test_pupil", first, **kw)
    b = Stage("second", "test_lgs", second, inputs=("first",), **kw)
    store = Store(tmp_path)
    items = plan(mini_cfg, StageGraph([a, b]), store)
    by_variant = {
        (it.stage.name, str(it.conditions["validity"])): it for it in items
    }  # fmt: skip
    for (name, v), it in by_variant.items():
        if name == "second":
            assert it.input_keys["first"] == by_variant[("first", v)].key
    run_plan(mini_cfg, items, store, make_executor(serial=True))
    e = store.lookup("test_lgs", {"validity": [True, False]})
    assert store.read(e.key).datasets["w"].data.tolist() == [2.0, 0.0]
    other = Stage("other", "test_lgs", second, inputs=("first",), reads=("ngs",),
                  conditions=("validity",), variants=lambda cfg: patterns(cfg)[:1])  # fmt: skip
    with pytest.raises(ValueError, match="fan-out"):
        plan(mini_cfg, StageGraph([a, other]), store)


def _late_reader_plan(cfg, store, blocks, late, late_inputs):
    """pupil, lgs, ``blocks`` (reads both) and ``late`` (reads ``late_inputs``), planned."""
    g = _stages()
    graph = StageGraph(
        [
            g["pupil"],
            g["lgs"],
            Stage("blocks", "test_blocks", blocks, reads=("lgs.radius_arcsec",),
                  inputs=("pupil", "lgs"), conditions=("elevation_deg",)),
            Stage("late", "test_lgs", late, reads=("name",), inputs=late_inputs,
                  conditions=("elevation_deg",)),
        ]
    )  # fmt: skip
    return plan(cfg, graph, store, None, [{"elevation_deg": 60.0}])


def test_a_product_is_released_after_its_last_reader(mini_cfg, tmp_path):
    """The build holds an input product only until the last stage that reads it."""
    import gc
    import weakref

    seen: dict[str, weakref.ref] = {}

    def blocks(ctx):
        seen["pupil"] = weakref.ref(ctx.inputs["pupil"])
        return _blocks(ctx)

    def late(ctx):  # reads lgs only: pupil's product must be gone by now
        gc.collect()
        assert seen["pupil"]() is None
        return StageResult({"x": Dataset(np.asarray(1.0), "1", ())})

    store = Store(tmp_path)
    items = _late_reader_plan(mini_cfg, store, blocks, late, ("lgs", "blocks"))
    assert [it.stage.name for it in items][-1] == "late"
    report = run_plan(mini_cfg, items, store, make_executor(serial=True))
    assert len(report.computed) == 4


def test_a_released_input_is_freed_during_the_stage_and_read_again_by_the_next(mini_cfg, tmp_path):
    """``ctx.release`` frees an input while its stage still runs (nothing else holds
    it); a later reader of the same product gets it again, read from the store."""
    import gc
    import weakref

    seen: dict[str, weakref.ref] = {}

    def blocks(ctx):
        d = float(ctx.input_array("pupil", "diameter"))
        seen["pupil"] = weakref.ref(ctx.inputs["pupil"])
        ctx.release("pupil")
        gc.collect()
        assert "pupil" not in ctx.inputs and seen["pupil"]() is None
        return StageResult({"blocks": Dataset(np.full((1, 3), d), "1", ("block", "i"))})

    def late(ctx):  # reads pupil again after its release
        got = float(ctx.input_array("pupil", "diameter"))
        return StageResult({"x": Dataset(np.asarray(got), "1", ())})

    store = Store(tmp_path)
    items = _late_reader_plan(mini_cfg, store, blocks, late, ("pupil", "blocks"))
    run_plan(mini_cfg, items, store, make_executor(serial=True))
    late_key = next(it.key for it in items if it.stage.name == "late")
    assert float(store.read(late_key).datasets["x"].data) == mini_cfg.telescope.diameter_m


def test_a_variant_estimate_sees_the_variant(mini_cfg, tmp_path):
    from morfeo_calib.pipeline.stage import Estimate

    fan = Stage(
        "fan",
        "test_pupil",
        _pupil,
        reads=("ngs",),
        conditions=("validity",),
        variants=lambda cfg: [{"validity": [True, False]}, {"validity": [True, True]}],
        variant_estimate=lambda cfg, c: Estimate(1.0, float(sum(c["validity"]))),
    )
    items = plan(mini_cfg, StageGraph([fan]), Store(tmp_path))
    assert sorted(it.estimate.flops for it in items) == [1.0, 2.0]
