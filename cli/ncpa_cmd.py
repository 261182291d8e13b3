"""``morfeo-calib ncpa``: truth-sensing presets, LUT updates from telemetry, Ref gains."""

from __future__ import annotations

from pathlib import Path

import typer

from morfeo_calib.config import load_config
from morfeo_calib.products.store import Store

from .common import console, handles_errors
from .params import ALTITUDE_M, ANGLE, ELEVATION, MAGNITUDE, RATE_HZ, output_file, writable_store

app = typer.Typer(help="NCPA look-up tables, presets and the Ref gain table.", no_args_is_help=True)


def planned_key(cfg, store: Store, stage: str) -> str:
    """The key the pipeline gives ``stage`` for ``cfg`` (condition-free stages)."""
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph

    items = plan(cfg, default_graph(), store, [stage], [{}])
    return next(it.key for it in items if it.stage.name == stage)


def _product(cfg, store: Store, stage: str, hint: str):
    from morfeo_calib.errors import ProductNotFoundError

    key = planned_key(cfg, store, stage)
    if not store.has(key):
        raise ProductNotFoundError(
            f"no {stage} product of this configuration in {store.root}: {hint}"
        )
    return store.read(key)


def head_lut(cfg, store: Store, lut_key: str | None):
    """The LUT product to use: ``lut_key`` (a key or unique prefix), else the newest
    version descending from the configuration's model LUT."""
    from morfeo_calib.errors import ProductNotFoundError
    from morfeo_calib.ncpa.lut import lut_head

    if lut_key:
        e = store.resolve(lut_key)
        if e.product != "ncpa_lut":
            raise ProductNotFoundError(f"--lut {lut_key}: a {e.product!r} product, not ncpa_lut")
        return store.read(e.key)
    root = planned_key(cfg, store, "ncpa_lut")
    return store.read(lut_head(store, root))


def command_matrix_for(cfg, store: Store, elevation_deg: float):
    """The store's command matrix of ``cfg`` at the elevation node nearest
    ``elevation_deg`` within ``ncpa.command_matrix_tolerance_deg`` (None when there is none)."""
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph

    tol = cfg.ncpa.command_matrix_tolerance_deg
    els = {
        float(e.conditions["elevation_deg"])
        for e in store.entries("command_matrix")
        if "elevation_deg" in e.conditions
    }
    for el in sorted(els, key=lambda v: (abs(v - elevation_deg), v)):
        if abs(el - elevation_deg) > tol:
            break
        items = plan(cfg, default_graph(), store, ["command_matrix"], [{"elevation_deg": el}])
        key = next(it.key for it in items if it.stage.name == "command_matrix")
        if store.has(key):
            return store.read(key)
    return None


@app.command("preset")
@handles_errors
def preset_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(
        Path("store"), "--store", help="Product store directory.", callback=writable_store
    ),
    elevation: float = typer.Option(
        ..., "--elevation", help="Elevation [deg], in (0, 90].", callback=ELEVATION
    ),
    derotation: float = typer.Option(
        ..., "--derotation", help="Derotation angle [deg].", callback=ANGLE
    ),
    sodium_altitude: float = typer.Option(
        ..., "--sodium-altitude", help="Sodium layer mean altitude [m].", callback=ALTITUDE_M
    ),
    asterism_rotation: float = typer.Option(
        0.0,
        "--asterism-rotation",
        help="Rotation of the NGS asterism in the relay frame [deg].",
        callback=ANGLE,
    ),
    lut: str = typer.Option(None, "--lut", help="LUT key (default: its newest version)."),
    out: Path = typer.Option(
        None, "--out", help="Also write the preset to this HDF5 file.", callback=output_file
    ),
) -> None:
    """Write the ``ncpa_preset`` for one condition: LGS modal and slope offsets from the
    LUT, Ref slope offsets from the field model. Exit 2 outside the table (beyond its
    margins) or above ``ncpa.max_preset_rms_nm``; nothing is written then."""
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.preset import make_preset
    from morfeo_calib.products.hdf5io import write_product

    cfg = load_config(config)
    st = Store(store, create=False)
    table = NCPALut.from_product(head_lut(cfg, st, lut))
    mc = command_matrix_for(cfg, st, elevation)
    product = make_preset(
        cfg, table, elevation, derotation, sodium_altitude, asterism_rotation, command_matrix=mc
    )
    st.write(product)
    if out is not None:
        write_product(product, out)
    md = product.metadata
    console.print(
        f"ncpa_preset {product.key[:12]} from ncpa_lut {table.key[:12]} (version "
        f"{table.version}): LGS {md['lgs_rms_nm']:.2f} nm RMS (interpolation ≤ "
        f"{md['interpolation_error_nm']:.2f} nm), Ref "
        + ", ".join(f"{k} {v:.2f} nm" for k, v in md["ref_rms_nm"].items())
    )
    src = md["modal_offsets_from"]
    console.print(
        "HO modal offsets: "
        + (
            f"Mc·s, command matrix {src.split()[1][:12]} at {md['command_matrix_elevation_deg']:g}°"
            if " " in src
            else "pupil-DM fit"
        )
    )
    if md["clamped_axes"]:
        console.print(f"edge value used within the margin on: {', '.join(md['clamped_axes'])}")
    if out is not None:
        console.print(f"written to {out}")


@app.command("update")
@handles_errors
def update_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(
        Path("store"), "--store", help="Product store directory.", callback=writable_store
    ),
    telemetry: list[Path] = typer.Option(..., "--telemetry", help="Ref telemetry files (HDF5)."),
    lut: str = typer.Option(None, "--lut", help="Parent LUT key (default: the newest)."),
) -> None:
    """Fit new LUT entries from Ref-loop telemetry (robust per-cell averaging) and write a
    new ``ncpa_lut`` version pointing at its parent; no update below
    ``ncpa.update.min_change_nm``. Exit 2 for unusable telemetry, nothing written."""
    import numpy as np

    from morfeo_calib.ncpa.lut import NCPALut, updated_product
    from morfeo_calib.ncpa.preset import lgs_modal_images
    from morfeo_calib.ncpa.telemetry import read_telemetry
    from morfeo_calib.ncpa.update import fit_update, observations_digest

    cfg = load_config(config)
    st = Store(store, create=False)
    obs = [read_telemetry(p) for p in telemetry]  # every file checked before anything
    parent = head_lut(cfg, st, lut)
    table = NCPALut.from_product(parent)
    images, used = [], set()
    for o in obs:  # the HO loop's modal images Mc·G at each observation's elevation
        mc = command_matrix_for(cfg, st, float(np.median(o.elevation_deg)))
        images.append(None if mc is None else lgs_modal_images(cfg, table, mc))
        used.add("pupil-DM fit" if mc is None else f"Mc {mc.key[:12]}")
    console.print("modal images: " + ", ".join(sorted(used)))
    outcome = fit_update(table, obs, cfg.ncpa.update, images)
    for r in outcome.rejected:
        console.print(f"outlier rejected: {r['observation']} in cell {tuple(r['cell'])}")
    if not outcome.issued:
        console.print(f"no update issued: {outcome.reason}")
        return
    product = updated_product(cfg, parent, outcome, observations_digest(obs), [o.name for o in obs])
    st.write(product)
    console.print(
        f"ncpa_lut {product.key[:12]} version {outcome.lut.version} (parent {parent.key[:12]}):"
        f" {outcome.updated_cells} cells updated, largest change "
        f"{outcome.max_change_m / 1e-9:.2f} nm"
    )


@app.command("ref-gain")
@handles_errors
def ref_gain_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
    r_mag: float = typer.Option(..., "--r-mag", help="NGS R-band magnitude.", callback=MAGNITUDE),
    rate: float = typer.Option(
        ..., "--rate", help="Ref frame rate [Hz] (a table node).", callback=RATE_HZ
    ),
) -> None:
    """The Ref integrator gain of the ``ref_gain_lut`` for one star and frame rate."""
    from morfeo_calib.ncpa.gain import lookup_gain

    cfg = load_config(config)
    p = _product(
        cfg,
        Store(store, create=False),
        "ref_gain_lut",
        "build it first (morfeo-calib build ref_gain_lut --config FILE --store DIR)",
    )
    console.print(f"Ref gain {lookup_gain(p, r_mag, rate):.4g} (R = {r_mag:g}, {rate:g} Hz)")
