"""``morfeo-calib build``: plan and run the stage graph into a product store."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.core import TyperCommand

from morfeo_calib.config import load_config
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
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store

from .common import console, err_console, handles_errors


def _cond(item: PlanItem) -> str:
    return (
        ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in item.conditions.items()
        )
        or "—"
    )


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
            f"{it.estimate.memory_bytes / 2**20:.1f}",
            f"{it.estimate.flops / 1e9:.2f}",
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
) -> BuildReport | None:
    cfg = load_config(config)
    graph = default_graph()
    nodes = elevation_nodes(cfg, elevation, elevations)
    # A dry run never creates the store; a missing store simply holds nothing yet.
    store = _EmptyStore() if dry_run and not store_dir.exists() else Store(store_dir)
    if use_estimates and isinstance(store, Store):
        cfg = apply_estimates(cfg, store)
    items = plan(cfg, graph, store, stages or None, nodes)
    if isinstance(store, Store):
        for item, problems in recheck_cached(items, store, full=verify_cache):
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
    check_memory(cfg, items)
    if dry_run:
        return None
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


def apply_estimates(cfg, store: Store):
    """``cfg`` with the store's latest valid mis-registration estimate and pupil
    registrations applied (printed). The mis-registration estimate is matched against the
    file's geometry first; the pupil registrations then replace the WFSs' own."""
    from morfeo_calib.misregistration.apply import effective_config
    from morfeo_calib.pupil.apply import effective_config as pupil_config

    cfg, notes = effective_config(cfg, store)
    for n in notes:
        tag = "[yellow]misregistration[/]" if n.applied else "misregistration"
        console.print(f"{tag} {n.describe()}")
    cfg, pupil_notes = pupil_config(cfg, store)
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
            None, "--scheduler", help="Address of an existing dask.distributed scheduler."
        ),
        dry_run: bool = typer.Option(
            False, "--dry-run", help="Print the plan (cache hits, memory, FLOPs); write nothing."
        ),
        verify_cache: bool = typer.Option(
            False,
            "--verify-cache",
            help="Re-hash every payload of the cached products before trusting them (by "
            "default only their header checksums and catalog entries are checked).",
        ),
        ignore_estimates: bool = typer.Option(
            False,
            "--ignore-estimates",
            help="Build for the configured DM placement even if the store holds a valid "
            "mis-registration estimate beyond the threshold.",
        ),
    ) -> None:
        """Build products: every stage (or STAGE…) at every requested elevation.

        The latest valid ``misregistration`` estimate of the store replaces a DM's
        configured placement when they differ by more than
        ``misregistration.update_threshold_pitch``; the geometry-dependent products are
        then rebuilt."""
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
        )
