"""``morfeo-calib store``: list, inspect, verify and compare the products of a store.

Exit codes: 0 ok; 2 usage error (no such store, key or file); 3 integrity error (corrupt
file, checksum mismatch, unknown product type, newer schema version).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from morfeo_calib.errors import EXIT_INTEGRITY, EXIT_USAGE, EXIT_VALIDATION_FAILED
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.hdf5io import inspect_file, verify_file
from morfeo_calib.products.store import Store, diff

from .common import console, err_console, fail, handles_errors
from .params import output_dir

app = typer.Typer(
    help="List, inspect, verify and compare stored products.",
    no_args_is_help=True,
    rich_markup_mode=None,
)

_DEFAULT_STORE = Path("store")
StoreOpt = Annotated[Path, typer.Option("--store", help="Product store directory.")]
_SHORT_KEY = 12


def _resolve(path_or_key: str, store: Path) -> Path:
    """A product file given by path, or by key (or unique key prefix) in ``store``."""
    p = Path(path_or_key)
    if p.is_file():
        return p
    return store / Store(store, create=False).resolve(path_or_key).path


def _created(iso: str) -> str:
    utc = iso.endswith(("Z", "+00:00"))
    return iso[:19] + "Z" if utc else iso[:19]


def _fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, tuple):
        return "×".join(map(str, x)) or "scalar"
    return str(x)


def _both(x, y) -> str:
    """One value when A and B agree, ``A / B`` otherwise."""
    return _fmt(x) if x == y else f"{_fmt(x)} / {_fmt(y)}"


def _row(table: Table, *cells: str) -> None:
    """Add a row of plain text (user data is never read as rich markup)."""
    table.add_row(*(escape(c) for c in cells))


def _print_problems(problems) -> None:
    for p in problems:
        err_console.print(
            f"[bold red]error:[/] {escape(p.format())}", soft_wrap=True, highlight=False
        )


@app.command("list")
@handles_errors
def list_products(
    store: StoreOpt = _DEFAULT_STORE,
    product: Annotated[str | None, typer.Option("--product", help="Only this type.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Table of the catalogued products: type, key, conditions, creation time."""
    entries = Store(store, create=False).entries(product)
    if as_json:
        typer.echo(json.dumps([e.to_json() for e in entries], indent=1, sort_keys=True))
        return
    if not entries:
        console.print(
            escape(f"no products in {store}" + (f" of type {product!r}" if product else ""))
        )
        return
    t = Table(title=escape(f"{len(entries)} product{'s' * (len(entries) != 1)} in {store}"))
    for col in ("product", "key", "conditions", "created"):
        t.add_column(col)
    for e in entries:
        _row(
            t, e.product, e.key[:_SHORT_KEY], canonical_json(e.conditions), _created(e.created_utc)
        )
    console.print(t)


@app.command("inspect")
@handles_errors
def inspect(
    path_or_key: Annotated[str, typer.Argument(help="Product file, or key (prefix) in --store.")],
    store: StoreOpt = _DEFAULT_STORE,
    verify: Annotated[bool, typer.Option("--verify", help="Also re-check every checksum.")] = False,
) -> None:
    """Root attributes and datasets (shape, dtype, units, dims) of one product."""
    path = _resolve(path_or_key, store)
    info = inspect_file(path)
    console.print(f"[bold]{escape(str(path))}[/]")
    t = Table(title="Root attributes", show_header=False)
    t.add_column("attribute", style="bold")
    t.add_column("value", overflow="fold")
    for name, value in sorted(info["attributes"].items()):
        _row(t, name, value if isinstance(value, str) else json.dumps(value, sort_keys=True))
    console.print(t)
    for note in info["notes"]:
        err_console.print(f"[bold yellow]warning:[/] {escape(note)}", soft_wrap=True)
    t = Table(title=f"Datasets ({len(info['datasets'])})")
    for col in ("name", "shape", "dtype", "units", "dims", "chunks", "sha256"):
        t.add_column(col, overflow="fold")
    for d in info["datasets"]:
        shape = "×".join(map(str, d["shape"])) or "scalar"
        chunks = "×".join(map(str, d["chunks"])) if d["chunks"] else "contiguous"
        if d["fletcher32"]:
            chunks += " +fletcher32"
        _row(
            t,
            d["name"],
            shape,
            d["dtype"],
            d["units"],
            ", ".join(d["dims"]),
            chunks,
            d["sha256"][:_SHORT_KEY],
        )
    console.print(t)
    if verify:
        problems = verify_file(path)
        if problems:
            _print_problems(problems)
            raise typer.Exit(EXIT_INTEGRITY)
        console.print(f"[green]ok[/] {escape(str(path))}: every checksum verified")


@app.command("verify")
@handles_errors
def verify(
    keys: Annotated[list[str] | None, typer.Argument(help="Keys to check (default: all).")] = None,
    store: StoreOpt = _DEFAULT_STORE,
) -> None:
    """Re-check every checksum; exit 0 when all good, 3 naming file and dataset otherwise."""
    st = Store(store, create=False)
    selected = list(keys) if keys else None
    n = len(selected) if selected is not None else len(st.entries())
    problems = st.verify_isolated(selected)  # a damaged file cannot hang or crash verify
    orphans = st.orphans() if selected is None else []
    for p in orphans:
        err_console.print(
            f"[bold yellow]warning:[/] {escape(str(p))}: product file not listed in the catalog "
            "(an interrupted write; rewriting the product lists it again)",
            soft_wrap=True,
        )
    if problems:
        _print_problems(problems)
        bad = len({p.key for p in problems})
        err_console.print(
            f"[bold red]{len(problems)} problem{'s' * (len(problems) != 1)}[/] in {bad} of "
            f"{n} product{'s' * (n != 1)} in {escape(str(store))}",
            soft_wrap=True,
        )
        raise typer.Exit(EXIT_INTEGRITY)
    console.print(
        f"[green]ok[/] {n} product{'s' * (n != 1)} in {escape(str(store))}: every checksum verified"
    )


#: ``store diff``: the products differ (as ``diff`` and ``cmp`` do: 0 same, 1 different).
EXIT_DIFFERENT = EXIT_VALIDATION_FAILED


@app.command("diff")
@handles_errors
def diff_cmd(
    a: Annotated[str, typer.Argument(help="First product: file, or key (prefix) in --store.")],
    b: Annotated[str, typer.Argument(help="Second product: file, or key (prefix) in --store.")],
    store: StoreOpt = _DEFAULT_STORE,
) -> None:
    """Per-dataset max absolute and max relative difference between two products; exit
    0 when every dataset is equal (values, shape, dtype, units), 1 when any differs."""
    pa, pb = _resolve(a, store), _resolve(b, store)
    rows = diff(pa, pb)
    t = Table(title=escape(f"A = {pa}\nB = {pb}"))
    for col in ("dataset", "status", "shape", "dtype", "units", "max |A−B|", "max rel"):
        t.add_column(col, overflow="fold")

    for r in rows:
        _row(
            t,
            r.name,
            r.status,
            _both(r.shape_a, r.shape_b),
            _both(r.dtype_a, r.dtype_b),
            _both(r.units_a, r.units_b),
            "" if r.max_abs is None else f"{r.max_abs:.3e}",
            "" if r.max_rel is None else f"{r.max_rel:.3e}",
        )
    console.print(t)
    n_diff = sum(r.differs for r in rows)
    console.print(f"{len(rows)} dataset{'s' * (len(rows) != 1)}, {n_diff} differing")
    if n_diff:
        raise typer.Exit(EXIT_DIFFERENT)


@app.command("export")
@handles_errors
def export_cmd(
    keys: Annotated[list[str], typer.Argument(help="Product keys (or unique prefixes).")],
    out: Annotated[Path, typer.Option("--out", help="Output directory.", callback=output_dir)],
    store: StoreOpt = _DEFAULT_STORE,
    fmt: Annotated[str, typer.Option("--format", help="Output format: specula.")] = "specula",
    n_modes: Annotated[
        list[str] | None,
        typer.Option("--n-modes", help="LOOP=N: filters per temporal-filter loop (repeatable)."),
    ] = None,
) -> None:
    """Write products in another tool's layout (SPECULA's FITS files; docs/specula.md)."""
    from morfeo_calib.products.export_specula import export_specula

    if fmt != "specula":
        fail(f"--format: unknown format {fmt!r} (known: specula)", EXIT_USAGE)
    modes = {}
    for item in n_modes or []:
        loop, _, n = item.partition("=")
        if not loop or not n.isdigit() or int(n) < 1:
            fail(f"--n-modes: expected LOOP=N with N >= 1, got {item!r}", EXIT_USAGE)
        modes[loop] = int(n)
    files = export_specula(Store(store, create=False), keys, out, n_modes=modes)
    for f in files:
        shape = "×".join(map(str, f.shape))
        console.print(escape(f"{f.path}  {f.specula_class}  {shape}  ({f.product} {f.key[:12]})"))
    console.print(f"[green]ok[/] {len(files)} file{'s' * (len(files) != 1)} in {escape(str(out))}")
