"""Plan and run a build: every selected stage at every condition node, incrementally.

The plan lists, for each condition node (e.g. each elevation of a grid) and each stage
in dependency order, the product key, whether the store already holds it (cache hit) and
the stage's cost estimate. Running the plan computes only the misses, reads the hits
from the store, and writes each new product atomically before the next stage starts, so
an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import gc
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from morfeo_calib.config.conditions import Conditions
from morfeo_calib.config.loader import config_sha256
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import EXIT_STAGE_FAILED, MorfeoError
from morfeo_calib.pipeline.executors import Executor
from morfeo_calib.pipeline.graph import StageGraph
from morfeo_calib.pipeline.holding import HeldProducts, return_freed_memory
from morfeo_calib.pipeline.keys import config_slice, normalise_conditions, stage_key
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext
from morfeo_calib.pipeline.view import restricted
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.product import Product
from morfeo_calib.products.store import Store

#: Most condition nodes one build plans (an elevation grid of 0.1° steps over 10–90°).
MAX_NODES = 1000


class StageFailed(MorfeoError):
    """A stage raised while computing (a numerical failure, a bug, or a read of a
    configuration field it does not declare); nothing was written for it. Exit code 4."""

    exit_code = EXIT_STAGE_FAILED


@dataclass
class PlanItem:
    stage: Stage
    node: dict[str, Any]
    conditions: dict[str, Any]
    key: str
    input_keys: dict[str, str]
    cached: bool
    estimate: Estimate
    #: Configuration fields the stage may read: its own ``reads`` and those of its inputs,
    #: transitively (they enter its key through the input keys).
    visible: tuple[str, ...] = ()


@dataclass
class BuildReport:
    items: list[PlanItem]
    computed: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def summary(self) -> str:
        return f"{len(self.computed)} built, {len(self.cached)} up to date"


def elevation_nodes(
    cfg: SystemConfig, elevation: float | None = None, grid: str | None = None
) -> list[dict[str, Any]]:
    """Condition nodes from ``--elevation DEG`` or ``--elevations START:STOP:STEP``.

    The grid includes STOP when it falls on the grid. Without either, the single node is
    the configuration's own elevation (from ``atmosphere.zenith_angle_deg``).
    """
    if elevation is not None and grid is not None:
        raise MorfeoError("give --elevation or --elevations, not both")
    if grid is not None:
        try:
            start, stop, step = (float(x) for x in grid.split(":"))
        except ValueError:
            raise MorfeoError(
                f"--elevations must be START:STOP:STEP in degrees (got {grid!r})"
            ) from None
        if not all(math.isfinite(x) for x in (start, stop, step)):
            raise MorfeoError(f"--elevations needs finite numbers (got {grid!r})")
        if step <= 0 or stop < start:
            raise MorfeoError(f"--elevations needs STEP > 0 and STOP ≥ START (got {grid!r})")
        n = int((stop - start) / step + 1e-9) + 1
        if n > MAX_NODES:
            raise MorfeoError(
                f"--elevations {grid} makes {n} nodes, more than the bound of {MAX_NODES}"
            )
        values = [round(start + i * step, 9) for i in range(n)]
    else:
        values = [Conditions.of_config(cfg).elevation_deg if elevation is None else elevation]
    nodes = []
    for v in values:
        c = Conditions(float(v))
        try:
            c.check()
        except ValueError as exc:
            raise MorfeoError(str(exc)) from None
        nodes.append(c.as_node())
    return nodes


def visible_reads(stages: Iterable[Stage]) -> dict[str, tuple[str, ...]]:
    """Per stage, the configuration fields its compute may read: its ``reads`` and, since
    an input's key is part of its key, every field its inputs may read (``stages`` in
    dependency order, as :meth:`StageGraph.order` gives them)."""
    out: dict[str, set[str]] = {}
    for st in stages:
        seen = set(st.reads)
        for dep in st.inputs:
            seen |= out[dep]
        out[st.name] = seen
    return {name: tuple(sorted(v)) for name, v in out.items()}


class KeyLookup(Protocol):
    """What :func:`plan` asks of a store: whether it holds a key."""

    def has(self, key: str) -> bool: ...


def plan(
    cfg: SystemConfig,
    graph: StageGraph,
    store: KeyLookup,
    targets: Iterable[str] | None = None,
    nodes: list[Mapping[str, Any]] | None = None,
    trace: dict[str, set[str]] | None = None,
) -> list[PlanItem]:
    """Plan ``targets`` (default: every stage) at every node. With ``trace``, the
    variants' undeclared configuration reads are recorded per stage instead of raising
    (see :func:`~morfeo_calib.pipeline.view.restricted`)."""
    stages = graph.order(targets)
    fanned = {st.name: st for st in stages if st.variants is not None}
    for st in stages:
        # a fan-out stage feeds only a fan-out stage over the same variants (variant by
        # variant: e.g. one degraded reconstructor per LGS validity pattern)
        bad = [d for d in st.inputs if d in fanned and fanned[d].variants is not st.variants]
        if bad:
            raise ValueError(f"stage {st.name!r} reads fan-out stage(s) {sorted(bad)}")
    visible = visible_reads(stages)
    # no node given: the configuration's own conditions (a stage that depends on the
    # elevation must find it in its key, not read it from the configuration)
    node_list: list[dict[str, Any]] = [dict(n) for n in (nodes or elevation_nodes(cfg))]
    items: list[PlanItem] = []
    seen: set[str] = set()  # a stage independent of the node is planned once
    for node in node_list:
        keys: dict[str, str] = {}
        variant_keys: dict[tuple[str, str], str] = {}
        for st in stages:
            slice_ = config_slice(cfg, st.reads)
            schema = st.schema_version
            rec = None if trace is None else trace.setdefault(st.name, set())
            view = restricted(cfg, visible[st.name], f"stage {st.name!r} (variants)", rec)
            for variant in st.variants(view) if st.variants is not None else [{}]:
                tag = canonical_json(variant)
                # the same variant of a fan-out input, else the input's (single) product
                inputs = {dep: variant_keys.get((dep, tag)) or keys[dep] for dep in st.inputs}
                conds = normalise_conditions({**node, **variant}, st.conditions)
                key = stage_key(st.name, st.version, slice_, inputs, conds, schema_version=schema)
                keys[st.name] = key
                variant_keys[(st.name, tag)] = key
                if key in seen:
                    continue
                seen.add(key)
                items.append(
                    PlanItem(
                        st,
                        node,
                        conds,
                        key,
                        inputs,
                        store.has(key),
                        st.cost(cfg, conds),
                        visible[st.name],
                    )
                )
    return items


def available_memory_bytes() -> int | None:
    """The machine's available memory [bytes] (``MemAvailable`` of /proc/meminfo, else
    the physical memory), ``None`` when unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (OSError, ValueError, AttributeError):
        return None


def memory_limit_bytes(cfg: SystemConfig) -> tuple[float | None, str]:
    """The build's memory budget [bytes] and where it comes from."""
    if cfg.compute.memory_limit_gib is not None:
        return cfg.compute.memory_limit_gib * 2**30, "compute.memory_limit_gib"
    avail = available_memory_bytes()
    return (None if avail is None else float(avail)), "the machine's available memory"


def check_memory(cfg: SystemConfig, items: Iterable[PlanItem]) -> None:
    """Refuse (MorfeoError, exit 2) a plan whose largest stage to build needs more memory
    than the budget (:func:`memory_limit_bytes`), before anything runs; the message names
    the stage, its conditions and both figures."""
    limit, source = memory_limit_bytes(cfg)
    if limit is None:
        return
    todo = [it for it in items if not it.cached]
    if not todo:
        return
    worst = max(todo, key=lambda it: it.estimate.memory_bytes)
    need = worst.estimate.memory_bytes
    if need > limit:
        where = canonical_json(worst.conditions) if worst.conditions else "default conditions"
        raise MorfeoError(
            f"stage {worst.stage.name!r} at {where} needs ≈ {need / 2**30:.3g} GiB, more than "
            f"the memory budget of {limit / 2**30:.3g} GiB ({source}); coarsen the "
            "configuration or raise compute.memory_limit_gib"
        )


class _NoStore:
    """Plans keys without asking a store what it holds."""

    def has(self, key: str) -> bool:
        return False


def node_keys(
    cfg: SystemConfig,
    graph: StageGraph,
    targets: Iterable[str] | None,
    node: Mapping[str, Any],
) -> list[tuple[str, dict, str]]:
    """Every ``(product type, conditions, key)`` the plan of ``targets`` holds at ``node``
    (the products independent of the node included)."""
    items = plan(cfg, graph, _NoStore(), targets, [node])
    return [(it.stage.product, it.conditions, it.key) for it in items]


def record_manifest(
    cfg: SystemConfig,
    graph: StageGraph,
    store: Store,
    targets: Iterable[str] | None,
    nodes: list[Mapping[str, Any]],
) -> None:
    """Record in ``store``'s manifest of ``cfg`` the keys built at each node, so that the
    runner reads them instead of re-planning (:meth:`Store.manifest`)."""
    targets = list(targets) if targets is not None else None
    sha = config_sha256(cfg)
    for node in nodes:
        store.record_manifest(sha, node, node_keys(cfg, graph, targets, node))


@dataclass
class CacheCheck:
    """What :func:`recheck_cached` found: the cached items that failed (marked to be
    rebuilt) with what was wrong, and the keys whose file had changed on disk (size or
    modification time) but re-hashed intact."""

    corrupt: list[tuple[PlanItem, list[str]]] = field(default_factory=list)
    changed_intact: list[str] = field(default_factory=list)


def recheck_cached(
    items: list[PlanItem], store: Store, full: bool = False, record: bool = True
) -> CacheCheck:
    """Check every cached product of the plan before trusting it (:meth:`Store.check`).

    Cheap by default: the file's size and modification time against those recorded when
    it was written, its header checksum and catalog entry; a file whose size or time
    changed is re-hashed whole. ``full`` re-hashes every payload. A product that fails is
    marked to be rebuilt (its ``cached`` becomes false) and listed with what was wrong,
    so that the caller can name the files. With ``record``, the new size and time of a
    changed file that re-hashed intact are recorded (it is not re-hashed next time).
    """
    cached = [it for it in items if it.cached]
    keys = [it.key for it in cached]
    changed = store.changed_files(keys)  # before the check: what was verified
    # in a child process (HDF5 may hang or crash on a damaged file), given the time to
    # re-hash what is re-hashed: 120 s plus 20 s per GB, as store verify
    rehashed = store.file_bytes(keys if full else list(changed))
    timeout_s = 120.0 + 20.0 * rehashed / 1e9
    found = store.check_isolated(keys, full=full, timeout_s=timeout_s)
    out = CacheCheck()
    for item in cached:
        problems = found.get(item.key, [])
        if problems:
            item.cached = False
            out.corrupt.append((item, [p.format() for p in problems]))
    intact = {
        k: stamp for k, (_, stamp) in changed.items() if stamp is not None and not found.get(k)
    }
    out.changed_intact = sorted(intact)
    if record and intact:
        store.record_stamps(intact)
    return out


Listener = Callable[[str, PlanItem, dict[str, Any]], None]


def run_plan(
    cfg: SystemConfig,
    items: list[PlanItem],
    store: Store,
    executor: Executor,
    listener: Listener | None = None,
    trace: dict[str, set[str]] | None = None,
) -> BuildReport:
    """Compute the misses of ``items`` in order, writing each product to ``store``.

    Each stage sees the configuration through its declared reads; with ``trace``, its
    undeclared reads are recorded (``trace[stage]``) instead of failing the stage."""
    report = BuildReport(items)
    held = HeldProducts(items, store)  # each product until its last reader, what it reads
    cfg_hash = config_sha256(cfg)
    notify = listener or (lambda event, item, info: None)

    def release(done: int) -> None:
        if held.after(done):
            return_freed_memory()

    for index, item in enumerate(items):
        if item.cached:
            report.cached.append(item.key)
            notify("cached", item, {})
            release(index)
            continue
        inputs = {
            name: held.get(k, index, item.stage.input_need(name))
            for name, k in item.input_keys.items()
        }
        rec = None if trace is None else trace.setdefault(item.stage.name, set())

        def progress(done: int, total: int, it: PlanItem = item) -> None:
            notify("progress", it, {"done": done, "total": total})

        def forget(name: str, it: PlanItem = item, given: dict = inputs) -> None:
            """ctx.release: free the input (nothing of the build holds it any more)."""
            given.pop(name, None)
            held.forget(it.input_keys[name])
            gc.collect()  # the stage's own cycles, if any, before the pages are returned
            return_freed_memory()

        ctx = StageContext(
            restricted(cfg, item.visible or item.stage.reads, f"stage {item.stage.name!r}", rec),
            item.conditions,
            inputs,
            executor.map,
            progress=progress,
            on_release=forget,
        )
        notify("start", item, {})
        t0 = time.perf_counter()
        try:
            result = item.stage.compute(ctx)
        except MorfeoError:
            raise
        except Exception as exc:  # a bug or a numerical failure: say which stage
            raise StageFailed(
                f"stage {item.stage.name!r} failed at {item.conditions or 'default conditions'}:"
                f" {type(exc).__name__}: {exc}"
            ) from exc
        product = Product(
            product=item.stage.product,
            key=item.key,
            datasets=result.datasets,
            config_sha256=cfg_hash,
            config_slice=config_slice(cfg, item.stage.reads),
            inputs=item.input_keys,
            conditions=item.conditions,
            metadata={
                "stage": item.stage.name,
                "stage_version": item.stage.version,
                **result.metadata,
            },
        )
        store.write(product)
        dt = time.perf_counter() - t0
        report.computed.append(item.key)
        report.seconds[item.key] = dt
        held.keep(product, index)
        del inputs, ctx, result, product
        release(index)
        notify("done", item, {"seconds": dt})
    return report
