"""``morfeo-calib schedule plan|next|build``: the elevation- and time-indexed updates."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from morfeo_calib.errors import MorfeoError

from .common import console, handles_errors
from .params import figure_file, output_file, writable_store

app = typer.Typer(
    help="Elevation- and time-indexed matrix updates: the night's nodes and their products.",
    no_args_is_help=True,
)


def _target(values: tuple[str, str]):
    from morfeo_calib.schedule.geometry import Target

    try:
        return Target.parse(*values)
    except ValueError as e:
        raise MorfeoError(f"--target {e}") from None


def _target_doc(tgt) -> dict:
    return {"ra_deg": round(math.degrees(tgt.ra), 10), "dec_deg": round(math.degrees(tgt.dec), 10)}


def _setup(config: Path, store_dir: Path):
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.schedule.products import NodeCatalog

    from .build_cmd import _EmptyStore, apply_estimates

    cfg = load_config(config)
    store = Store(store_dir) if store_dir.exists() else _EmptyStore()
    if isinstance(store, Store):
        cfg = apply_estimates(cfg, store)
    return cfg, store, NodeCatalog(cfg, default_graph(), store)


def _iso(t0, seconds: float) -> str:
    import astropy.units as u

    if not math.isfinite(seconds):
        return "—"
    t = t0 + seconds * u.s  # rounded to the nearest second, not truncated
    return (t + (round(t.unix) - t.unix) * u.s).isot[:19] + "Z"


_SHORT = {"elevation_deg": "el", "pfdm_rotation_deg": "pfdm", "field_rotation_deg": "ρ"}


def _cond(c: dict) -> str:
    return " ".join(f"{_SHORT.get(k, k)} {v:g}°" for k, v in c.items())


def _quiet(*args, **kwargs) -> None:
    """``--json``: nothing but the document on stdout."""


def _emit(doc: dict, as_json: bool, out: Path | None) -> None:
    """``--json``: the document on stdout (nothing else printed); ``--out FILE``: written
    to FILE (atomically)."""
    if as_json:
        typer.echo(json.dumps(doc, indent=1, default=float))
    if out is not None:
        _write_json(out, doc, quiet=as_json)


def _write_json(path: Path, doc: dict, quiet: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float))
    tmp.replace(path)
    if not quiet:
        console.print(f"wrote {path}")


def _write_png(path: Path, plan: dict, quiet: bool) -> None:
    """The timeline figure, written atomically (``--png``'s format checked when parsed)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise MorfeoError("--png needs matplotlib: pip install 'morfeo-calib[plot]'") from None
    import matplotlib.pyplot as plt

    from morfeo_calib.schedule.figure import timeline_figure

    fig = timeline_figure(plan)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    if not quiet:
        console.print(f"wrote {path}")


def _grids_line(grids) -> str:
    ref = "—" if grids.ref_step_deg is None else f"{grids.ref_step_deg:g}°"
    return (
        f"node spacing: HO {grids.ho_step_deg:g}° elevation (allowed {grids.ho_allowed_deg:.4f}°,"
        f" bound by {grids.ho_binding_plane}), LO {grids.lo_step_deg:g}° and Ref {ref} of field"
        " rotation"
    )


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="schedule")


TARGET_HELP = (
    "Target ICRS right ascension and declination: decimal degrees (150.25 -30.5) or "
    "sexagesimal, RA in hours (10:01:00 -30:30:00, 10h01m00s -30d30m00s)."
)
JSON_HELP = "Print the result as JSON on stdout instead of tables."
OUT_HELP = "Also write the result as JSON to this file."


@app.command("plan")
@handles_errors
def plan_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    target: tuple[str, str] = typer.Option(..., "--target", help=TARGET_HELP),
    night: str = typer.Option(..., "--night", help="Date YYYY-MM-DD of the night's evening."),
    start: str = typer.Option(None, "--start", help="Start (UTC ISO time) within the night."),
    end: str = typer.Option(None, "--end", help="End (UTC ISO time) within the night."),
    store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    out: Path = typer.Option(None, "--out", help=OUT_HELP, callback=output_file),
    png: Path = typer.Option(
        None, "--png", help="Write the timeline figure (PNG) here.", callback=figure_file
    ),
) -> None:
    """The night's timeline: each HO node (elevation, PFDM angle) and LO/Ref node (field
    rotation), when it is needed, its product keys and whether the store has them."""
    from morfeo_calib.schedule.timeline import LOOPS, night_plan

    tgt = _target(target)
    say = _quiet if as_json else console.print
    cfg, _, catalog = _setup(config, store)
    p = night_plan(cfg, tgt, night, start, end)
    t0 = p.t0
    say(
        f"target RA {math.degrees(tgt.ra):g}° Dec {math.degrees(tgt.dec):g}°, night {night}: dark "
        f"{_iso(t0, p.dark_s[0])} – {_iso(t0, p.dark_s[1])} UTC; observed "
        + ", ".join(f"{_iso(t0, a)} – {_iso(t0, b)}" for a, b in p.spans_s)
    )
    say(_grids_line(p.grids))
    rows = []
    table = Table(title="Update timeline (UTC)")
    for col in ("loop", "node", "needed", "until", "products", "store"):
        table.add_column(col)
    for s in p.segments:
        info = catalog.summary(s.loop, s.conditions)
        rows.append(
            {
                "loop": s.loop,
                "index": s.index,
                "conditions": s.conditions,
                "needed": _iso(t0, s.start_s),
                "until": _iso(t0, s.end_s),
                **info,
            }
        )
        n_miss = len(info["missing"])
        table.add_row(
            s.loop,
            _cond(s.conditions),
            rows[-1]["needed"][11:19],
            rows[-1]["until"][11:19],
            str(info["n_products"]),
            "[green]in store[/]" if not n_miss else f"[yellow]{n_miss} missing[/]",
        )
    say(table)
    counts = {loop: len(p.nodes(loop)) for loop in LOOPS}
    switches = {loop: sum(s.loop == loop for s in p.segments) for loop in LOOPS}
    missing_ho = sum(not catalog.summary("ho", n)["in_store"] for n in p.nodes("ho"))
    say(
        "distinct nodes: "
        + ", ".join(f"{k.upper()} {counts[k]} ({switches[k]} in use)" for k in LOOPS)
        + f"; HO nodes missing from the store: {missing_ho}"
    )
    for a, b in p.unresolved_s:
        say(
            f"[yellow]warning[/]: {_iso(t0, a)} – {_iso(t0, b)}: the field rotation outruns the "
            "node grid even at the finest sampling (zenith passage): the LO/Ref nodes switch "
            "as fast as listed there"
        )
    doc = {
        "target": _target_doc(tgt),
        "night": night,
        "dark": [_iso(t0, x) for x in p.dark_s],
        "observed": [[_iso(t0, a), _iso(t0, b)] for a, b in p.spans_s],
        "grids": asdict(p.grids),
        "nodes": counts,
        "switches": switches,
        "timeline": rows,
        "unresolved": [[_iso(t0, a), _iso(t0, b)] for a, b in p.unresolved_s],
    }
    _emit(doc, as_json, out)
    if png is not None:
        _write_png(png, doc, quiet=as_json)


@app.command("next")
@handles_errors
def next_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    target: tuple[str, str] = typer.Option(..., "--target", help=TARGET_HELP),
    time: str = typer.Option(..., "--time", help="UTC ISO time, e.g. 2026-12-18T02:00:00."),
    store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    out: Path = typer.Option(None, "--out", help=OUT_HELP, callback=output_file),
) -> None:
    """The product set valid at TIME (one node per loop) and when it expires."""
    from morfeo_calib.schedule.timeline import current_nodes

    tgt = _target(target)
    say = _quiet if as_json else console.print
    cfg, _, catalog = _setup(config, store)
    t, segs = current_nodes(cfg, tgt, time)
    doc = {"target": _target_doc(tgt), "time": t.isot[:19] + "Z", "loops": {}}
    for s in segs:
        info = catalog.summary(s.loop, s.conditions)
        doc["loops"][s.loop] = {
            "conditions": s.conditions,
            "expires": _iso(t, s.end_s),
            "expires_in_s": s.end_s,
            **info,
        }
        state = "in store" if info["in_store"] else f"{len(info['missing'])} missing"
        say(
            f"{s.loop.upper():3s} {_cond(s.conditions)}: valid until {_iso(t, s.end_s)} UTC "
            f"({s.end_s:.0f} s), {info['n_products']} products, {state}"
        )
        for stage, keys in info["keys"].items():
            say(
                f"    {stage:24s} "
                + " ".join(k[:12] for k in keys[:8])
                + (f" … ({len(keys)})" if len(keys) > 8 else "")
            )
    first = min(s.end_s for s in segs)
    doc["expires"] = _iso(t, first)
    doc["expires_in_s"] = first
    say(f"the product set expires at {_iso(t, first)} UTC (in {first:.0f} s)")
    _emit(doc, as_json, out)


@app.command("build")
@handles_errors
def build_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    target: tuple[str, str] = typer.Option(..., "--target", help=TARGET_HELP),
    night: str = typer.Option(..., "--night", help="Date YYYY-MM-DD of the night's evening."),
    start: str = typer.Option(None, "--start", help="Start (UTC ISO time) within the night."),
    end: str = typer.Option(None, "--end", help="End (UTC ISO time) within the night."),
    store: Path = typer.Option(
        Path("store"), "--store", help="Product store directory.", callback=writable_store
    ),
    with_ngs: bool = typer.Option(
        False, "--with-ngs", help="Also build the LO and Ref nodes (cheap; else on demand)."
    ),
    scheduler: str = typer.Option(
        None,
        "--scheduler",
        help="Address of an existing dask.distributed scheduler (default: "
        "compute.scheduler_address, else a local cluster).",
    ),
    cluster: str = typer.Option(
        None,
        "--cluster",
        help="Cluster started for the build: 'local' (default; compute.n_workers worker "
        "processes) or 'slurm' (compute.slurm, dask-jobqueue).",
    ),
    workers: int = typer.Option(
        None, "--workers", help="Worker processes of the local cluster (compute.n_workers)."
    ),
) -> None:
    """Build every HO node of the night missing from the store, each node an independent
    dask task on worker processes (nodes already in the store are not recomputed;
    node-independent products are built once, first)."""
    from morfeo_calib.pipeline.cluster import NodeSpec
    from morfeo_calib.products.store import Store
    from morfeo_calib.schedule.timeline import night_plan

    from .build_cmd import build_on_cluster, check_cluster_options

    tgt = _target(target)
    cfg, _, catalog = _setup(config, store)
    scheduler = scheduler or cfg.compute.scheduler_address
    check_cluster_options(cfg, scheduler, cluster, workers)
    p = night_plan(cfg, tgt, night, start, end)
    st = Store(store)
    loops = ("ho", "lo", "ref") if with_ngs else ("ho",)
    groups = []
    for loop in loops:
        nodes = p.nodes(loop)
        groups.append((NodeSpec(loop=loop), nodes))
        todo = sum(not catalog.summary(loop, n)["in_store"] for n in nodes)
        console.print(f"{loop.upper()}: {len(nodes)} nodes, {todo} to build")
    report = build_on_cluster(cfg, catalog.graph, st, groups, scheduler, cluster, workers)
    secs = np.asarray([s for r in report.results.values() for s in r["seconds"].values()] or [0.0])
    console.print(
        f"[green]schedule build complete[/]: {report.summary()} in {store} "
        f"({secs.sum():.1f} s of stage time)"
    )
