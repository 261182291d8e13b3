"""Condition nodes as independent tasks on a dask.distributed cluster of worker processes.

A build over several nodes (elevations of a grid, the HO nodes of a night) splits into

* one *shared* task: the missing products that more than one node needs (the modal
  bases, the projection, …: node-independent), built first, once;
* one task per node: that node's missing products, in dependency order, its blocks on
  the worker's own threads (``compute.threads_per_worker``).

Every task re-plans its node in the worker against the store, so a product already there
(built by another node, an earlier build or a retry) is read, never recomputed, and writes
each product through :meth:`Store.write` (temporary file, then rename and catalog update
under the catalog's ``flock``): workers in different processes of one host write into one
store safely. A worker killed mid-task leaves at most a temporary file of a dead process,
removed when the store is next opened, and no catalog entry.

Memory. A task declares the largest memory estimate of the stages it builds
(:class:`~morfeo_calib.pipeline.stage.Estimate`); it runs only on a worker whose declared
memory — its ``MEMORY`` resource (``dask worker --resources MEMORY=<bytes>``; the clusters
started here declare it), else its ``memory_limit`` — is at least that. When every worker
declares ``MEMORY`` the task also consumes it while it runs (dask resources), so tasks
that do not fit together do not run together on one worker. A task no worker can hold is
refused before anything runs (:class:`PlacementError`, exit 2).

Failures (exit codes of :mod:`morfeo_calib.errors`): the scheduler unreachable or lost
during the build → :class:`SchedulerLost` (exit 2: the cluster named by ``--scheduler`` or
the configuration is not usable); a worker lost while running a task (killed by a signal,
by the operating system or its nanny for exceeding its memory) more often than the
scheduler's ``distributed.scheduler.allowed-failures`` → :class:`WorkerLost` (exit 5: the
operating system took the process away); a stage raising in a worker → the stage's own
error (:class:`~morfeo_calib.pipeline.build.StageFailed`, exit 4). In every case the
nodes that completed keep their (complete) products and a rerun builds only the rest.
"""

from __future__ import annotations

import concurrent.futures
import importlib
import math
import os
import socket
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import EXIT_OS, EXIT_USAGE, MorfeoError
from morfeo_calib.pipeline.build import PlanItem, plan, run_plan
from morfeo_calib.pipeline.graph import StageGraph
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.store import Store

#: The default stage graph, as the workers import it (``module:function``).
DEFAULT_GRAPH = "morfeo_calib.pipeline.registry:default_graph"
#: Name of the dask resource a worker declares its memory under [bytes].
MEMORY_RESOURCE = "MEMORY"


class PlacementError(MorfeoError):
    """No worker of the cluster declares enough memory for a task (exit 2)."""

    exit_code = EXIT_USAGE


class SchedulerLost(MorfeoError):
    """The dask scheduler cannot be reached, or went away during the build (exit 2)."""

    exit_code = EXIT_USAGE


class WorkerLost(MorfeoError):
    """A worker process died while running a task (signal, out of memory) (exit 5)."""

    exit_code = EXIT_OS


@dataclass(frozen=True)
class NodeSpec:
    """What a node's plan holds: ``targets`` (``None``: every stage) and, for a schedule
    node, its ``loop`` (``"ho"``, ``"lo"``, ``"ref"``: the plan of
    :func:`morfeo_calib.schedule.products.node_items`)."""

    targets: tuple[str, ...] | None = None
    loop: str | None = None


def load_graph(factory: str) -> StageGraph:
    """The stage graph made by ``factory`` (``"package.module:function"``)."""
    module, _, name = factory.partition(":")
    return getattr(importlib.import_module(module), name)()


def node_plan(
    cfg: SystemConfig, graph: StageGraph, store, spec: NodeSpec, node: Mapping[str, Any]
) -> list[PlanItem]:
    """The plan of one node (every product it needs, cached or not)."""
    if spec.loop is not None:
        from morfeo_calib.schedule.products import node_items

        return node_items(cfg, graph, store, spec.loop, node)
    return plan(cfg, graph, store, spec.targets, [dict(node)])


@dataclass
class NodeTask:
    """One task: the keys it builds (``None``: the node's whole plan), its node and the
    memory [bytes] and FLOPs of what it builds."""

    name: str
    node: dict[str, Any]
    keys: tuple[str, ...] | None
    memory_bytes: float
    flops: float
    n_build: int
    spec: NodeSpec = NodeSpec()


@dataclass
class ClusterReport:
    """What a distributed build did, task by task (``results``: the workers' answers)."""

    tasks: list[NodeTask]
    results: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def computed(self) -> list[str]:
        return [k for r in self.results.values() for k in r["computed"]]

    def summary(self) -> str:
        n_tasks = sum(1 for t in self.tasks if t.n_build)
        workers = {r["worker"] for r in self.results.values()}
        return (
            f"{len(self.computed)} built in {n_tasks} task{'s' * (n_tasks != 1)} on "
            f"{len(workers)} worker{'s' * (len(workers) != 1)}"
        )


def split_tasks(
    cfg: SystemConfig,
    graph: StageGraph,
    store,
    spec: NodeSpec,
    nodes: Iterable[Mapping[str, Any]],
    force: Iterable[str] = (),
) -> list[NodeTask]:
    """The shared task (products more than one node needs, missing from the store) then
    one task per node with something to build (``force``: keys to rebuild although
    catalogued). Memory and FLOPs are the plan's estimates of the products each task
    builds (its largest stage, their sum)."""
    force = set(force)
    per_node = [(dict(n), node_plan(cfg, graph, store, spec, n)) for n in nodes]
    for _, items in per_node:
        for it in items:
            if it.key in force:
                it.cached = False
    uses: dict[str, int] = {}
    for _, items in per_node:
        for it in {it.key: it for it in items}.values():
            uses[it.key] = uses.get(it.key, 0) + 1
    shared: dict[str, PlanItem] = {}
    for _, items in per_node:
        for it in items:
            if uses[it.key] > 1 and not it.cached:
                shared.setdefault(it.key, it)
    tasks = []
    prefix = "" if spec.loop is None else f"{spec.loop}:"
    if shared:
        todo = list(shared.values())
        tasks.append(_task(prefix + "shared", per_node[0][0], tuple(shared), todo, spec))
    for node, items in per_node:
        todo = [it for it in items if not it.cached and it.key not in shared]
        tasks.append(_task(prefix + canonical_json(node), node, None, todo, spec))
    return tasks


def _task(name: str, node: dict, keys, todo: list[PlanItem], spec: NodeSpec) -> NodeTask:
    mem = max((it.estimate.memory_bytes for it in todo), default=0.0)
    flops = sum(it.estimate.flops for it in todo)
    return NodeTask(name, node, keys, mem, flops, len(todo), spec)


def build_task(
    cfg: SystemConfig,
    store_root: str,
    graph_factory: str,
    spec: NodeSpec,
    node: dict[str, Any],
    keys: tuple[str, ...] | None,
    threads: int,
    force: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run in a worker: plan ``node`` against the store and build what is missing (only
    ``keys`` when given; ``force``: keys rebuilt although catalogued, e.g. found corrupt),
    blocks on ``threads`` local threads. Returns the keys computed, the keys found cached,
    the stage seconds and who ran it (host, pid, worker)."""
    from morfeo_calib.pipeline.executors import make_executor

    graph = load_graph(graph_factory)
    store = Store(store_root)
    items = node_plan(cfg, graph, store, spec, node)
    if keys is not None:
        wanted = set(keys)
        items = [it for it in items if it.key in wanted]
    for it in items:
        if it.key in force:
            it.cached = False
    executor = make_executor(workers=threads)
    try:
        report = run_plan(cfg, items, store, executor)
    finally:
        executor.close()
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = "local"
    return {
        "computed": report.computed,
        "cached": report.cached,
        "seconds": report.seconds,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "worker": worker,
    }


# ---------------------------------------------------------------------- placement


def worker_memory(info: Mapping[str, Any]) -> tuple[float, bool]:
    """A worker's declared memory [bytes] (``MEMORY`` resource, else ``memory_limit``;
    ``inf`` when it declares neither) and whether it came from the resource."""
    res = (info.get("resources") or {}).get(MEMORY_RESOURCE)
    if res is not None:
        return float(res), True
    limit = info.get("memory_limit") or 0
    return (float(limit) if limit else math.inf), False


def placements(
    tasks: Iterable[NodeTask], workers: Mapping[str, Mapping[str, Any]]
) -> dict[str, dict[str, Any]]:
    """Per task name, the ``client.submit`` keywords that keep it off workers too small
    for it; :class:`PlacementError` when no worker can hold a task. ``workers`` is the
    scheduler's ``scheduler_info()["workers"]`` (address → info)."""
    if not workers:
        raise PlacementError("the dask cluster has no worker")
    mem = {addr: worker_memory(info) for addr, info in workers.items()}
    out: dict[str, dict[str, Any]] = {}
    all_resource = all(from_res for _, from_res in mem.values())
    for t in tasks:
        if not t.n_build:
            continue
        fits = sorted(a for a, (m, _) in mem.items() if m >= t.memory_bytes)
        if not fits:
            best = max(m for m, _ in mem.values())
            raise PlacementError(
                f"task {t.name} needs ≈ {t.memory_bytes / 2**30:.3g} GiB but the largest "
                f"worker of the cluster declares {best / 2**30:.3g} GiB; start workers with "
                f"more memory (dask worker --resources {MEMORY_RESOURCE}=<bytes>, "
                "compute.slurm.memory_gib) or coarsen the configuration"
            )
        if all_resource:
            out[t.name] = {"resources": {MEMORY_RESOURCE: t.memory_bytes}}
        else:
            out[t.name] = {"workers": fits, "allow_other_workers": False}
    return out


# ---------------------------------------------------------------------- running

Listener = Callable[[str, NodeTask, dict[str, Any]], None]


def connect(address: str, timeout_s: float = 10.0):
    """A client of the scheduler at ``address`` (:class:`SchedulerLost` when none)."""
    from distributed import Client

    try:
        return Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as exc:
        raise SchedulerLost(f"cannot reach the dask scheduler at {address!r}: {exc}") from None


def run_tasks(
    client,
    cfg: SystemConfig,
    store: Store,
    tasks: list[NodeTask],
    graph_factory: str = DEFAULT_GRAPH,
    threads: int = 1,
    listener: Listener | None = None,
    force: Iterable[str] = (),
    workers: Mapping[str, Mapping[str, Any]] | None = None,
) -> ClusterReport:
    """Run ``tasks`` (:func:`split_tasks`) on ``client``'s cluster: the shared task first,
    then the nodes concurrently. Raises the first failure (see the module docstring) once
    every task has finished or failed; the completed ones keep their products.

    ``workers`` (address → ``{"resources": …, "memory_limit": …}``) places the tasks
    instead of the workers connected now (a SLURM cluster's declared workers, before its
    jobs start)."""
    notify = listener or (lambda event, task, info: None)
    report = ClusterReport(tasks)
    todo = [t for t in tasks if t.n_build]
    if not todo:
        return report
    if workers is None:
        try:
            workers = client.scheduler_info()["workers"]
        except (OSError, TimeoutError) as exc:
            raise SchedulerLost(f"lost the dask scheduler: {exc}") from None
    where = placements(todo, workers)
    force = tuple(sorted(force))
    shared = [t for t in todo if t.keys is not None]
    nodes = [t for t in todo if t.keys is None]
    try:
        for batch in (shared, nodes):
            _run_batch(
                client,
                cfg,
                store,
                batch,
                graph_factory,
                threads,
                force,
                where,
                report,
                notify,
            )
    finally:
        store.clean_stale_tmp()  # temporaries of a killed worker (its pid is dead)
    return report


def _run_batch(client, cfg, store, batch, graph_factory, threads, force, where, report, notify):
    if not batch:
        return
    from distributed import as_completed

    futures = {}
    try:
        for t in batch:
            fut = client.submit(
                build_task,
                cfg,
                str(store.root),
                graph_factory,
                t.spec,
                t.node,
                t.keys,
                threads,
                force,
                key=f"morfeo-{t.name}-{time.time_ns()}",
                pure=False,
                **where[t.name],
            )
            futures[fut] = t
            notify("submitted", t, {})
        errors: list[tuple[NodeTask, BaseException]] = []
        for fut in as_completed(list(futures)):
            t = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - classified below
                errors.append((t, exc))
                notify("failed", t, {"error": exc})
                continue
            report.results[t.name] = result
            notify("done", t, result)
    except (OSError, TimeoutError) as exc:
        raise SchedulerLost(f"lost the dask scheduler during the build: {exc}") from None
    if errors:
        raise _classify(*errors[0])


def _classify(task: NodeTask, exc: BaseException) -> MorfeoError:
    """The error a failed task is reported as (module docstring)."""
    if isinstance(exc, MorfeoError):
        return exc
    from distributed.scheduler import KilledWorker

    if isinstance(exc, KilledWorker):
        return WorkerLost(
            f"a dask worker died while building {task.name} (killed by a signal, or by the "
            "system or its nanny for exceeding its memory); nothing of that task was "
            "written — rerun to build it"
        )
    # CommClosedError is an OSError; a future cancelled under us (the scheduler restarted
    # or lost our client) a concurrent.futures.CancelledError
    if isinstance(exc, concurrent.futures.CancelledError):
        why = "the connection to the scheduler was lost and the task cancelled"
    elif isinstance(exc, (OSError, TimeoutError)):
        why = " ".join((str(exc) or type(exc).__name__).split())
    else:
        why = None
    if why is not None:
        return SchedulerLost(
            f"lost the dask scheduler while building {task.name} ({why}); nothing of that "
            "task was written — rerun once the scheduler is back"
        )
    from morfeo_calib.pipeline.build import StageFailed

    return StageFailed(f"task {task.name} failed in a worker: {type(exc).__name__}: {exc}")
