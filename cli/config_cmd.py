"""``morfeo-calib config``: validate, show and publish the configuration schema."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from morfeo_calib.config import derived, load_config
from morfeo_calib.config.field_docs import field_rows
from morfeo_calib.config.schema import write_schemas
from morfeo_calib.errors import EXIT_OS

from .common import check_number, console, fail, handles_errors
from .params import output_dir, output_file, printable

app = typer.Typer(
    help="Validate and inspect system configurations.",
    no_args_is_help=True,
    rich_markup_mode=None,
)


@app.command("validate")
@handles_errors
def validate(file: Path = typer.Argument(..., help="YAML configuration file.")) -> None:
    """Validate FILE; exit 0 when valid, 2 with one line per problem otherwise."""
    cfg = load_config(file)
    console.print(f"[green]ok[/] {escape(str(file))}: configuration '{escape(cfg.name)}' is valid")


@app.command("show")
@handles_errors
def show(
    file: Path = typer.Argument(..., help="YAML configuration file."),
    zenith_angle_deg: float = typer.Option(
        None, "--zenith", help="Zenith angle [deg] for the derived geometry."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    fields: bool = typer.Option(
        False,
        "--fields",
        help="List every field: the value in use, its default, whether the file sets it, "
        "and its description.",
    ),
) -> None:
    """Print the resolved configuration (defaults included) and its derived geometry."""
    check_number("--zenith", zenith_angle_deg, 0.0, 80.0, high_open=True, unit="°")
    cfg = load_config(file)
    geo = derived.summary(cfg, zenith_angle_deg)
    if as_json:
        doc = {"config": cfg.model_dump(mode="json"), "derived": geo}
        if fields:
            doc["fields"] = field_rows(cfg)
        typer.echo(json.dumps(doc, indent=2, ensure_ascii=False))
        return
    if fields:
        _print_fields(cfg)
        return
    console.print(f"[bold]{cfg.name}[/] — {cfg.description}")
    console.print(
        f"zenith {geo['zenith_angle_deg']:.2f}° (elevation {geo['elevation_deg']:.2f}°), "
        f"airmass {geo['airmass']:.4f}, LGS range {geo['lgs_range_m'] / 1e3:.3f} km, "
        f"r0(500 nm) {geo['r0_zenith_m'] * 100:.2f} cm at zenith, "
        f"{geo['r0_los_m'] * 100:.2f} cm along the line of sight"
    )
    t = Table(title="Wavefront sensors")
    for col in (
        "name",
        "kind",
        "source",
        "lenslets",
        "subap \\[m]",
        "valid",
        "slopes",
        "Δt \\[ms]",
    ):
        t.add_column(col)
    for w in cfg.wfs:
        g = geo["wfs"][w.name]
        t.add_row(
            w.name,
            w.kind,
            w.source,
            f"{w.n_subap}×{w.n_subap}",
            f"{g['subaperture_m']:.3f}",
            str(g["valid_subapertures"]),
            str(g["slopes"]),
            f"{g['integration_time_s'] * 1e3:g}",
        )
    console.print(t)
    t = Table(title="Deformable mirrors")
    for col in (
        "name",
        "conjugation \\[m]",
        "pitch \\[m]",
        "meta-pupil \\[m]",
        "actuators",
        "modes",
    ):
        t.add_column(col)
    for dm in cfg.dms:
        g = geo["dms"][dm.name]
        t.add_row(
            dm.name,
            f"{dm.conjugation_m:g}",
            f"{dm.pitch_m:g}",
            f"{g['metapupil_m']:.2f}",
            str(g["actuators"]),
            f"{dm.n_modes} from mode {dm.first_mode}",
        )
    console.print(t)
    t = Table(title="Reconstruction layers")
    for col in ("layer", "distance \\[m]", "meta-pupil \\[m]", "zonal elements", "modes"):
        t.add_column(col)
    for i, ly in enumerate(cfg.reconstruction):
        g = geo["layers"][f"L{i}"]
        t.add_row(
            f"L{i}",
            f"{ly.distance_m:g}",
            f"{g['metapupil_m']:.2f}",
            str(g["zonal_elements"]),
            f"{ly.n_modes} from mode {ly.first_mode}",
        )
    console.print(t)
    total_slopes = sum(g["slopes"] for g in geo["wfs"].values() if g["kind"] == "lgs")
    total_modes = sum(ly.n_modes for ly in cfg.reconstruction)
    console.print(
        f"HO problem: {total_slopes} LGS slopes, {total_modes} layer modes, "
        f"{sum(dm.n_modes for dm in cfg.dms)} DM modes, "
        f"{geo['projection_directions']} projection directions"
    )


@app.command("schema")
@handles_errors
def schema(
    out: Path = typer.Option(
        Path("schemas"), "--out", help="Directory for the JSON Schemas.", callback=output_dir
    ),
) -> None:
    """Write the JSON Schemas generated from the models into OUT."""
    for p in write_schemas(out):
        console.print(f"wrote {p}")


@app.command("import-specula")
@handles_errors
def import_specula_cmd(
    files: list[Path] = typer.Argument(..., help="SPECULA PARAMS.yml, then CALIB/override files."),
    out: Path = typer.Option(
        ..., "--out", help="Configuration file to write (YAML).", callback=output_file
    ),
    name: str = typer.Option(
        None, "--name", help="Configuration name (default: file stem).", callback=printable
    ),
    precision: int = typer.Option(
        1,
        "--precision",
        help="SPECULA's global precision (its run option): 0 double (compute.dtype "
        "float64), 1 single (float32, SPECULA's default).",
    ),
) -> None:
    """Map SPECULA parameter files onto a configuration; list what is not mapped, and why.

    Exit 0 when the written configuration is valid, 2 (with its problems) when it is not
    or when the SPECULA files cannot be mapped (the message names the YAML path).
    """
    import yaml

    from morfeo_calib.config.loader import parse_config
    from morfeo_calib.config.specula_import import import_specula, summarize
    from morfeo_calib.errors import ConfigError

    result = import_specula(files, name=name, precision=precision)
    lines = summarize(result.unmapped)
    header = [f"# imported from SPECULA: {', '.join(p.name for p in files)}", "#"]
    header += ["# not mapped (path: reason):"] + [f"#   {ln}" for ln in lines]
    header += ["#", "# assumptions:"] + [f"#   {n}" for n in result.notes]
    text = "\n".join(header) + "\n" + yaml.safe_dump(result.config, sort_keys=False)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(out)
    except OSError as exc:
        if tmp.parent.is_dir():
            tmp.unlink(missing_ok=True)
        fail(f"--out {out}: cannot write ({exc.strerror})", EXIT_OS)
    n = len(result.unmapped)
    console.print(f"wrote {escape(str(out))}: {n} SPECULA field{'s' * (n != 1)} not mapped")
    for ln in lines:
        console.print("  " + escape(ln), soft_wrap=True)
    console.print("assumptions:")
    for note in result.notes:
        console.print("  " + escape(note), soft_wrap=True)
    try:
        cfg = parse_config(text, source=str(out))
    except ConfigError as exc:
        exc.source = str(out)
        raise
    console.print(f"[green]ok[/] {escape(str(out))}: configuration '{escape(cfg.name)}' is valid")


def _print_fields(cfg) -> None:
    t = Table(title=f"Fields of {cfg.name} (set: given in the file; otherwise its default)")
    for col in ("field", "value", "default", "", "description"):
        t.add_column(col)
    for r in field_rows(cfg):
        default = "required" if r["required"] else json.dumps(r["default"], ensure_ascii=False)
        t.add_row(
            escape(r["path"]),
            escape(json.dumps(r["value"], ensure_ascii=False)),
            escape(default),
            "set" if r["set"] else "",
            escape(r["description"]),
        )
    console.print(t)
