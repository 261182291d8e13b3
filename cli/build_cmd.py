"""``morfeo-calib build``: plan and run the stage graph into a product store."""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.core import TyperCommand

from morfeo_calib.config import load_config
from morfeo_calib.errors import MorfeoError
from morfeo_calib.pipeline.build import (
    BuildReport,
    PlanItem,
    check_memory,
    elevation_nodes,
    plan,
    recheck_cached,
    record_manifest,
    run_plan,
)
from morfeo_calib.pipeline.cluster import (
    MEMORY_RESOURCE,
    ClusterReport,
    NodeSpec,
    connect,
    placements,
    run_tasks,
    split_tasks,
)
from morfeo_calib.pipeline.clusters import CLUSTERS, local_cluster, slurm_cluster, slurm_config
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store

from .common import check_writable_store, console, err_console, handles_errors


def _cond(item: PlanItem) -> str:
    return (
        ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in item.conditions.items()
        )
        or "—"
    )


def _sig(x: float) -> str:
    """Three significant figures, in plain notation down to 1e-4 (a small stage's cost
    is not shown as 0)."""
    return f"{x:.3g}" if x == 0 or abs(x) >= 1e-4 else f"{x:.1e}"


def print_plan(items: list[PlanItem]) -> None:
    t = Table(title="Build plan")
    for col in ("stage", "conditions", "key", "status", "memory [MiB]", "GFLOP"):
        t.add_column(col)
    mem = flops = 0.0
    for it in items:
        status = "[green]up to date[/]" if it.cached else "[yellow]build[/]"
        t.add_row(
            it.stage.name,
            _cond(it),
            it.key[:12],
            status,
            _sig(it.estimate.memory_bytes / 2**20),
            _sig(it.estimate.flops / 1e9),
        )
        if not it.cached:
            mem = max(mem, it.estimate.memory_bytes)
            flops += it.estimate.flops
    console.print(t)
    n_build = sum(not it.cached for it in items)
    console.print(
        f"{n_build} to build, {len(items) - n_build} up to date; "
        f"peak stage memory ≈ {mem / 2**30:.2f} GiB, total ≈ {flops / 1e9:.1f} GFLOP"
    )


def execute(
    config: Path,
    store_dir: Path,
    stages: list[str] | None,
    elevation: float | None,
    elevations: str | None,
    scheduler: str | None,
    dry_run: bool = False,
    quiet: bool = False,
    use_estimates: bool = True,
    verify_cache: bool = False,
    cluster: str | None = None,
    workers: int | None = None,
    accept_unverified: bool = False,
) -> BuildReport | ClusterReport | None:
    cfg = load_config(config)
    scheduler = scheduler or cfg.compute.scheduler_address
    check_cluster_options(cfg, scheduler, cluster, workers)
    if not dry_run:  # refused before any work, the store untouched
        check_writable_store("--store", store_dir)
    graph = default_graph()
    nodes = elevation_nodes(cfg, elevation, elevations)
    # A dry run never creates the store; a missing store simply holds nothing yet.
    store = _EmptyStore() if dry_run and not store_dir.exists() else Store(store_dir)
    if use_estimates and isinstance(store, Store):
        cfg = apply_estimates(cfg, store, accept_unverified)
    items = plan(cfg, graph, store, stages or None, nodes)
    corrupt = []
    if isinstance(store, Store):
        checked = recheck_cached(items, store, full=verify_cache, record=not dry_run)
        if checked.changed_intact:
            n = len(checked.changed_intact)
            console.print(
                f"{n} cached product{'s' * (n != 1)} changed on disk since written (size or "
                "modification time, or none recorded): re-hashed, intact"
            )
        for item, problems in checked.corrupt:
            corrupt.append(item.key)
            err_console.print(
                f"[bold yellow]warning:[/] cached {escape(item.stage.name)} product is corrupt, "
                + ("it will be rebuilt" if dry_run else "rebuilding it")
                + ":",
                soft_wrap=True,
            )
            for msg in problems:
                err_console.print("  " + msg, markup=False, soft_wrap=True)
    if dry_run:
        print_plan(items)
        if cluster == "slurm":
            print_job_script(cfg)
    check_memory(cfg, items)
    if dry_run:
        return None
    if scheduler or cluster:
        spec = NodeSpec(tuple(stages) if stages else None)
        report = build_on_cluster(
            cfg, graph, store, [(spec, nodes)], scheduler, cluster, workers, corrupt, quiet
        )
        record_manifest(cfg, graph, store, stages or None, nodes)
        console.print(f"[green]build complete[/]: {report.summary()} in {store_dir}")
        return report
    executor = make_executor(scheduler, cfg.compute.n_workers)
    try:
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            console=console,
            disable=quiet,
            transient=False,
        ) as progress:
            tasks: dict[str, int] = {}

            def listener(event: str, item: PlanItem, info: dict) -> None:
                label = escape(f"{item.stage.name} [{_cond(item)}]")
                if event == "cached":
                    progress.add_task(label, total=1, completed=1, status="up to date")
                elif event == "start":
                    tasks[item.key] = progress.add_task(label, total=None, status="building")
                elif event == "progress":
                    progress.update(tasks[item.key], total=info["total"], completed=info["done"])
                elif event == "done":
                    progress.update(
                        tasks[item.key],
                        total=1,
                        completed=1,
                        status=f"built in {info['seconds']:.1f} s",
                    )

            report = run_plan(cfg, items, store, executor, listener)
    finally:
        executor.close()
    record_manifest(cfg, graph, store, stages or None, nodes)
    console.print(f"[green]build complete[/]: {report.summary()} in {store_dir}")
    return report


def check_cluster_options(cfg, scheduler: str | None, cluster: str | None, workers) -> None:
    """Refuse (exit 2) ``--cluster`` values, combinations and worker counts that make no
    sense, before anything runs."""
    if cluster is not None and cluster not in CLUSTERS:
        raise MorfeoError(f"--cluster must be one of {', '.join(CLUSTERS)} (got {cluster!r})")
    if cluster is not None and scheduler:
        raise MorfeoError(
            "give --cluster (start a cluster) or --scheduler / compute.scheduler_address "
            "(use a running one), not both"
        )
    if workers is not None and not 1 <= workers <= 1024:
        raise MorfeoError(f"--workers must be in [1, 1024] (got {workers})")
    if cluster == "slurm":
        slurm_config(cfg)


def print_job_script(cfg) -> None:
    """The SLURM job script ``--cluster slurm`` would submit (nothing is submitted)."""
    sc = slurm_cluster(cfg)
    try:
        s = cfg.compute.slurm
        console.print(
            f"SLURM job script ({s.jobs} job{'s' * (s.jobs != 1)} of {s.processes} worker"
            f"{'s' * (s.processes != 1)}):",
        )
        console.print(sc.job_script(), markup=False, highlight=False, soft_wrap=True)
    finally:
        sc.close()


def build_on_cluster(
    cfg,
    graph,
    store: Store,
    groups: list[tuple[NodeSpec, list[dict]]],
    scheduler: str | None,
    cluster: str | None,
    workers: int | None,
    force=(),
    quiet: bool = False,
) -> ClusterReport:
    """Build the nodes of each ``(spec, nodes)`` group as independent tasks
    (:mod:`morfeo_calib.pipeline.cluster`) on the scheduler at ``scheduler``, or on a
    cluster started for the build: ``"local"``
    (``workers`` or ``compute.n_workers`` worker processes sharing the memory budget) or
    ``"slurm"`` (``compute.slurm``). No cluster is started when nothing is missing."""
    from distributed import Client

    from morfeo_calib.pipeline.build import memory_limit_bytes

    tasks = [
        t for spec, nodes in groups for t in split_tasks(cfg, graph, store, spec, nodes, force)
    ]
    n_todo = sum(1 for t in tasks if t.n_build)
    if not n_todo:
        return ClusterReport(tasks)
    declared = None  # the workers a cluster started here will have, placed before it starts
    if cluster == "slurm":
        s = cfg.compute.slurm
        n, per = s.jobs * s.processes, s.memory_gib * 2**30 / s.processes
    elif not scheduler:
        n = workers or cfg.compute.n_workers
        budget = memory_limit_bytes(cfg)[0]
        per = math.inf if budget is None else budget / n
    if not scheduler:
        declared = {
            f"{cluster or 'local'}-{i}": {"resources": {MEMORY_RESOURCE: per}} for i in range(n)
        }
        placements(tasks, declared)  # refuse before starting anything
    if scheduler:
        client, started = connect(scheduler), None
    elif cluster == "slurm":
        started = slurm_cluster(cfg)
        started.scale(jobs=s.jobs)
        client = Client(started)
    else:
        started = local_cluster(cfg, n, budget)
        client = Client(started)
        declared = None  # its workers are connected: place on what they declare

    def listener(event: str, task, info: dict) -> None:
        if quiet:
            return
        if event == "done":
            console.print(
                f"  {escape(task.name)}: {len(info['computed'])} built, "
                f"{len(info['cached'])} up to date (worker {escape(info['worker'])})"
            )
        elif event == "failed":
            err_console.print(f"  {escape(task.name)}: failed", soft_wrap=True)

    if not quiet:
        console.print(
            f"{n_todo} task{'s' * (n_todo != 1)} on "
            + (scheduler if scheduler else f"a {cluster or 'local'} cluster")
        )
    try:
        return run_tasks(
            client,
            cfg,
            store,
            tasks,
            threads=cfg.compute.threads_per_worker,
            listener=listener,
            force=force,
            workers=declared,
        )
    finally:
        client.close()
        if started is not None:
            started.close()


def apply_estimates(cfg, store: Store, accept_unverified: bool = False):
    """``cfg`` with the store's mis-registration estimates (per DM) and pupil registrations
    (per WFS) applied where they may be (printed: what is applied, from which product,
    what is superseded or refused). The mis-registration estimates are matched against
    the file's geometry first; the pupil registrations then replace the WFSs' own.
    ``accept_unverified``: apply estimates that could not be cross-checked too."""
    from morfeo_calib.misregistration.apply import effective_config
    from morfeo_calib.pupil.apply import effective_config as pupil_config

    cfg, notes = effective_config(cfg, store, accept_unverified=accept_unverified)
    for n in notes:
        tag = "[yellow]misregistration[/]" if n.applied else "misregistration"
        console.print(f"{tag} {n.describe()}")
    cfg, pupil_notes = pupil_config(cfg, store, accept_unverified=accept_unverified)
    for n in pupil_notes:
        tag = "[yellow]pupil[/]" if n.applied else "pupil"
        console.print(f"{tag} {n.describe()}")
    return cfg


class _EmptyStore:
    """Stand-in for a store that does not exist yet (dry run writes nothing)."""

    def has(self, key: str) -> bool:
        return False


class _BuildCommand(TyperCommand):
    """``build --help`` ends with the stage list (computed only when help is shown)."""

    def format_epilog(self, ctx, formatter) -> None:
        names = [st.name for st in default_graph().order(None)]
        formatter.write_paragraph()
        formatter.write_text("Stages (dependency order): " + ", ".join(names) + ".")
        super().format_epilog(ctx, formatter)


def register(app: typer.Typer) -> None:
    @app.command("build", cls=_BuildCommand)
    @handles_errors
    def build(
        stages: list[str] = typer.Argument(None, help="Stages to build (default: all)."),
        config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
        store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
        elevation: float = typer.Option(None, "--elevation", help="Elevation [deg]."),
        elevations: str = typer.Option(
            None, "--elevations", help="Elevation grid START:STOP:STEP [deg]."
        ),
        scheduler: str = typer.Option(
            None,
            "--scheduler",
            help="Address of an existing dask.distributed scheduler: the nodes run there as "
            "independent tasks (default: compute.scheduler_address).",
        ),
        cluster: str = typer.Option(
            None,
            "--cluster",
            help="Start a dask cluster for the build: 'local' (worker processes on this "
            "machine) or 'slurm' (compute.slurm, dask-jobqueue; with --dry-run the job "
            "script is printed).",
        ),
        workers: int = typer.Option(
            None, "--workers", help="Worker processes of --cluster local (compute.n_workers)."
        ),
        dry_run: bool = typer.Option(
            False, "--dry-run", help="Print the plan (cache hits, memory, FLOPs); write nothing."
        ),
        verify_cache: bool = typer.Option(
            False,
            "--verify-cache",
            help="Re-hash every payload of the cached products before trusting them (by "
            "default their size and modification time, header checksums and catalog "
            "entries are checked, and a file whose size or time changed is re-hashed).",
        ),
        ignore_estimates: bool = typer.Option(
            False,
            "--ignore-estimates",
            help="Build for the configured DM placement even if the store holds a valid "
            "mis-registration estimate beyond the threshold.",
        ),
        accept_unverified: bool = typer.Option(
            False,
            "--accept-unverified",
            help="Also apply estimates flagged unverified (a DM seen by a single "
            "measurement pair, no noise statement, a flux map an error would leave "
            "unchanged), after a person has checked them.",
        ),
    ) -> None:
        """Build products: every stage (or STAGE…) at every requested elevation.

        Per DM, the newest ``misregistration`` estimate of the store that measured it
        replaces the DM's configured placement when it is valid, verified (or
        --accept-unverified) and they differ by more than
        ``misregistration.update_threshold_pitch``; likewise per WFS for
        ``pupil_registration``. The geometry-dependent products are then rebuilt."""
        execute(
            config,
            store,
            stages,
            elevation,
            elevations,
            scheduler,
            dry_run,
            use_estimates=not ignore_estimates,
            verify_cache=verify_cache,
            cluster=cluster,
            workers=workers,
            accept_unverified=accept_unverified,
        )
