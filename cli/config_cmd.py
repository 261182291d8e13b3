"""``morfeo-calib config``: validate, show and publish the configuration schema."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from morfeo_calib.config import derived, load_config
from morfeo_calib.config.schema import write_schemas

from .common import check_number, console, handles_errors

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
    console.print(f"[green]ok[/] {file}: configuration '{cfg.name}' is valid")


@app.command("show")
@handles_errors
def show(
    file: Path = typer.Argument(..., help="YAML configuration file."),
    zenith_angle_deg: float = typer.Option(
        None, "--zenith", help="Zenith angle [deg] for the derived geometry."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
) -> None:
    """Print the resolved configuration (defaults included) and its derived geometry."""
    check_number("--zenith", zenith_angle_deg, 0.0, 80.0, high_open=True, unit="°")
    cfg = load_config(file)
    geo = derived.summary(cfg, zenith_angle_deg)
    if as_json:
        doc = {"config": cfg.model_dump(mode="json"), "derived": geo}
        typer.echo(json.dumps(doc, indent=2, ensure_ascii=False))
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
    out: Path = typer.Option(Path("schemas"), "--out", help="Directory for the JSON Schemas."),
) -> None:
    """Write the JSON Schemas generated from the models into OUT."""
    for p in write_schemas(out):
        console.print(f"wrote {p}")
