"""``morfeo-calib pupil``: WFS pupil-image registration from subaperture flux maps."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from morfeo_calib.config import load_config
from morfeo_calib.errors import MorfeoError, ValidationFailed

from .common import MAX_SEED, check_number, console, handles_errors
from .params import SEED, output_file, positive_int, writable_store

app = typer.Typer(
    help="WFS pupil-image registration (flux maps).",
    no_args_is_help=True,
    rich_markup_mode=None,
)


class PupilEstimateInvalid(ValidationFailed):
    """The fit ran but some WFS's estimate is invalid (χ², 1σ, convergence)."""


def runner_flux_maps(cfg, wfs_names, *, seed: int, noise: bool, frames: int):
    """Flux maps of the runner's true pupil images (``validation.true_wfs_pupil``)."""
    import numpy as np

    from morfeo_calib.pupil.fit import FluxMap
    from morfeo_calib.runner.pupil_flux import flux_map

    rng = np.random.default_rng(seed) if noise else None
    out = []
    for name in wfs_names:
        f, s = flux_map(cfg, name, frames=frames, rng=rng)
        out.append(FluxMap(name, f, s, source=f"runner (seed {seed}, {frames} frames)"))
    return out


def print_verdicts(verdicts) -> None:
    t = Table(title="Pupil registration (shift in subapertures, lenslet axes)")
    for col in ("WFS", "shift x ± 1σ", "shift y ± 1σ", "magnification ± 1σ", "χ²/dof", "valid"):
        t.add_column(col)
    for v in verdicts:
        f = v.fit
        i = f.image

        def pm(name, value, fmt, f=f):
            return f"{value:{fmt}} ± {f.std_of(name):.2g}"

        t.add_row(
            f.wfs,
            pm("shift_x", i.shift_x, ".4f"),
            pm("shift_y", i.shift_y, ".4f"),
            pm("magnification", i.magnification, ".2e"),
            f"{f.chi2_per_dof:.3g} (≤ {v.chi2_limit:.3g})",
            "[green]yes[/]" if v.valid else f"[bold red]no[/] {v.reason}",
        )
    console.print(t)


def execute(
    config: Path,
    store_dir: Path,
    measured: Path | None,
    from_runner: bool,
    *,
    seed: int = 0,
    noise: bool = True,
    frames: int = 100,
    wfs: list[str] | None = None,
    save_measured: Path | None = None,
):
    """Fit, write the ``pupil_registration`` product, exit 1 when a WFS's fit is invalid."""
    from morfeo_calib.products.store import Store
    from morfeo_calib.pupil.flux_io import read_flux, write_flux
    from morfeo_calib.pupil.product import estimate_all, to_product

    if (measured is None) == (not from_runner):
        raise MorfeoError("give exactly one of --measured FILE or --from-runner")
    cfg = load_config(config)
    sensors = {w.name: w for w in cfg.wfs}
    if from_runner:
        check_number("--seed", seed, 0, MAX_SEED)
        check_number("--frames", frames, 1, 10**7)
        names = list(wfs or [w.name for w in cfg.wfs if w.kind == "lgs"])
        for n in names:
            if n not in sensors:
                raise MorfeoError(f"--wfs {n!r}: no such WFS; WFSs: {sorted(sensors)}")
        maps = runner_flux_maps(cfg, names, seed=seed, noise=noise, frames=frames)
        source = "runner"
        if save_measured is not None:
            write_flux(save_measured, maps)
            console.print(f"flux maps written to {save_measured}")
    else:
        if not measured.is_file():
            raise MorfeoError(f"--measured {measured}: no such file")
        maps = read_flux(measured)
        if wfs:
            missing = sorted(set(wfs) - {m.wfs for m in maps})
            if missing:
                raise MorfeoError(
                    f"--wfs {missing}: not in {measured.name}; it holds {[m.wfs for m in maps]}"
                )
            maps = [m for m in maps if m.wfs in set(wfs)]
        source = f"file {measured.name}"
    verdicts = estimate_all(cfg, maps)
    product = to_product(cfg, verdicts, maps, source=source)
    Store(store_dir).write(product)
    print_verdicts(verdicts)
    console.print(f"pupil_registration product {product.key} written to {store_dir}")
    for v in verdicts:
        if v.valid and v.unverified:
            console.print(
                f"[yellow]unverified[/] {v.fit.wfs}: {v.unverified}; build applies it only "
                "with --accept-unverified",
                soft_wrap=True,
            )
    bad = [f"{v.fit.wfs}: {v.reason}" for v in verdicts if not v.valid]
    if bad:
        raise PupilEstimateInvalid("pupil estimate invalid for " + "; ".join(bad))
    console.print("[green]ok[/] valid estimate")
    return verdicts, product


@app.command("estimate")
@handles_errors
def estimate_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(
        Path("store"), "--store", help="Product store directory.", callback=writable_store
    ),
    measured: Path = typer.Option(None, "--measured", help="Measured flux maps (HDF5)."),
    from_runner: bool = typer.Option(
        False, "--from-runner", help="Flux maps of the runner's true pupil images."
    ),
    seed: int = typer.Option(0, "--seed", help="Runner noise seed.", callback=SEED),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Runner photon/read noise."),
    frames: int = typer.Option(
        100, "--frames", help="Frames averaged per runner map.", callback=positive_int
    ),
    wfs: list[str] = typer.Option(
        None, "--wfs", help="WFS to fit (default: all in the file; the LGS WFSs from the runner)."
    ),
    save_measured: Path = typer.Option(
        None,
        "--save-measured",
        help="Also write the runner's flux maps (HDF5).",
        callback=output_file,
    ),
) -> None:
    """Fit each WFS's pupil registration (shift, magnification, anamorphosis) from its
    subaperture flux map and store a ``pupil_registration`` product; ``build`` applies it.

    Exit 1 when some WFS's estimate is invalid; exit 2 for flux maps that cannot be used
    (shape, non-finite values, non-positive 1σ); exit 3 for a checksum mismatch."""
    execute(
        config,
        store,
        measured,
        from_runner,
        seed=seed,
        noise=noise,
        frames=frames,
        wfs=wfs,
        save_measured=save_measured,
    )
