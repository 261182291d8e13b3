"""``morfeo-calib misreg``: SPRINT mis-registration estimation into the product store."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from morfeo_calib.config import load_config
from morfeo_calib.config.conditions import configured_elevation, zenith_from_elevation
from morfeo_calib.errors import MorfeoError, ValidationFailed

from .common import MAX_SEED, check_number, console, handles_errors
from .params import AMPLITUDE_NM, ELEVATION, SEED, output_file, positive_int, writable_store

app = typer.Typer(
    help="Mis-registration (SPRINT) estimation.",
    no_args_is_help=True,
    rich_markup_mode=None,
)


class EstimateInvalid(ValidationFailed):
    """The estimation ran but did not give a valid estimate (divergence, capture range)."""


def _chi2_cell(p) -> str:
    """χ²/dof with its upper bound, and against the noise alone with its lower bound."""
    if p.chi2_per_dof is None:
        return "– (no noise statement)"
    cell = f"{p.chi2_per_dof:.3g} (≤ {p.chi2_limit:.3g})"
    if p.chi2_noise_per_dof is not None and p.chi2_lower is not None:
        cell += f"; noise alone {p.chi2_noise_per_dof:.3g} (≥ {p.chi2_lower:.3g})"
    return cell


def print_outcome(cfg, outcome) -> None:
    from morfeo_calib.misregistration.parameters import human

    pitch = {d.name: d.pitch_m for d in cfg.dms}
    t = Table(title="SPRINT pair estimates")
    for col in ("WFS", "DM", "estimate ± 1σ", "iter", "χ²/dof", "valid"):
        t.add_column(col)
    for p in outcome.pairs:
        vals = ", ".join(
            f"{n} {human(n, v, pitch[p.dm])} ± {human(n, s, pitch[p.dm]).split(' (')[0]}"
            for n, v, s in zip(p.parameters, p.values, p.std, strict=True)
        )
        t.add_row(
            p.wfs,
            p.dm,
            vals,
            str(p.iterations),
            _chi2_cell(p),
            "[green]yes[/]" if p.valid else f"[bold red]no[/] {p.reason}",
        )
    console.print(t)
    for name, m in outcome.dm_estimates.items():
        std = outcome.dm_std_pitch.get(name)
        head = f"{name} (1σ {std:.2g} pitch)" if std is not None else name
        console.print(
            f"{head}: shift ({m.shift_x_m:.4g}, {m.shift_y_m:.4g}) m = "
            f"({m.shift_x_m / pitch[name]:.3g}, {m.shift_y_m / pitch[name]:.3g}) pitch, "
            f"rotation {human('rotation', m.rotation_rad)}, "
            f"magnification {human('magnification', m.magnification)}"
        )
    comb = outcome.combined
    for name in getattr(comb, "wfs_estimated", ()) or ():
        w = comb.wfs[name]
        sub = {x.name: cfg.telescope.diameter_m / x.n_subap for x in cfg.wfs}[name]
        console.print(
            f"{name} pupil (not applied by build): shift ({w.shift_x_m / sub:.3g}, "
            f"{w.shift_y_m / sub:.3g}) subaperture, rotation {human('rotation', w.rotation_rad)},"
            f" magnification {human('magnification', w.magnification)}"
        )
    for d in getattr(outcome.combined, "degeneracies", None) or ():
        console.print(f"degenerate: {d.description} (singular value {d.singular_value:.3g})")


def execute(
    config: Path,
    store_dir: Path,
    measured: Path | None,
    from_runner: bool,
    *,
    elevation: float | None = None,
    seed: int = 0,
    noise: bool = True,
    repeats: int = 2,
    amplitude_nm: float = 500.0,
    wfs: list[str] | None = None,
    dm: list[str] | None = None,
    save_measured: Path | None = None,
):
    """Estimate, write the ``misregistration`` product, exit 1 when it is invalid."""
    from morfeo_calib.misregistration.campaign import (
        estimate_into_store,
        measure_from_runner,
        store_bases,
    )

    if (measured is None) == (not from_runner):
        raise MorfeoError("give exactly one of --measured FILE or --from-runner")
    if measured is not None:  # options of the runner's measurement, not of a file's
        given = [
            opt
            for opt, v in (("--wfs", wfs), ("--dm", dm), ("--elevation", elevation),
                           ("--save-measured", save_measured))
            if v
        ]  # fmt: skip
        if given:
            raise MorfeoError(
                f"{', '.join(given)}: only with --from-runner (--measured {measured.name} "
                "gives its own pairs and elevation)"
            )
    cfg = load_config(config)
    bases = store_bases(cfg, store_dir)
    if from_runner:
        elev = configured_elevation(cfg) if elevation is None else elevation
        check_number("--elevation", elev, 10.0, 90.0, low_open=True, unit="°")
        check_number("--seed", seed, 0, MAX_SEED)
        meas = measure_from_runner(
            cfg,
            zenith_from_elevation(elev),
            seed=seed,
            noise=noise,
            repeats=repeats,
            amplitude_m=amplitude_nm * 1e-9,
            wfs_names=wfs,
            dm_names=dm,
            bases=bases.bases,
        )
        source = "runner"
        if save_measured is not None:
            from morfeo_calib.misregistration.measured_io import write_measured

            write_measured(save_measured, meas)
            console.print(f"measured matrices written to {save_measured}")
    else:
        from morfeo_calib.misregistration.measured_io import read_measured

        if not measured.is_file():
            raise MorfeoError(f"--measured {measured}: no such file")
        meas = read_measured(measured)
        source = f"file {measured.name}"
    outcome, product = estimate_into_store(cfg, store_dir, meas, source=source, bases=bases)
    print_outcome(cfg, outcome)
    console.print(f"misregistration product {product.key} written to {store_dir}")
    for d, why in sorted(outcome.unverified.items()):
        console.print(
            f"[yellow]unverified[/] {d}: {why}; build applies it only with --accept-unverified",
            soft_wrap=True,
        )
    if not outcome.valid:
        raise EstimateInvalid("estimate invalid: " + "; ".join(outcome.reasons))
    console.print("[green]ok[/] valid estimate")
    return outcome, product


@app.command("estimate")
@handles_errors
def estimate_cmd(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(
        Path("store"), "--store", help="Product store directory.", callback=writable_store
    ),
    measured: Path = typer.Option(
        None, "--measured", help="Measured interaction matrices (HDF5 or FITS) or telemetry."
    ),
    from_runner: bool = typer.Option(
        False, "--from-runner", help="Measure by push-pull on the runner's independent model."
    ),
    elevation: float = typer.Option(
        None, "--elevation", help="Elevation [deg] (runner).", callback=ELEVATION
    ),
    seed: int = typer.Option(0, "--seed", help="Runner noise seed.", callback=SEED),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Runner WFS noise."),
    repeats: int = typer.Option(
        2, "--repeats", help="Push-pull pairs per probe.", callback=positive_int
    ),
    amplitude_nm: float = typer.Option(
        500.0,
        "--amplitude-nm",
        help="Push-pull amplitude [nm RMS of mode].",
        callback=AMPLITUDE_NM,
    ),
    wfs: list[str] = typer.Option(None, "--wfs", help="LGS WFS to measure (default: all)."),
    dm: list[str] = typer.Option(None, "--dm", help="DMs to measure (default: all)."),
    save_measured: Path = typer.Option(
        None,
        "--save-measured",
        help="Also write the runner's measured matrices (HDF5).",
        callback=output_file,
    ),
) -> None:
    """Estimate DM/WFS mis-registrations (SPRINT) and store a ``misregistration`` product.

    Exit 1 when the estimate is invalid (divergence, outside the capture range); exit 2
    for a measurement that cannot be used (shape, NaN, zeros, no signal)."""
    execute(
        config,
        store,
        measured,
        from_runner,
        elevation=elevation,
        seed=seed,
        noise=noise,
        repeats=repeats,
        amplitude_nm=amplitude_nm,
        wfs=wfs,
        dm=dm,
        save_measured=save_measured,
    )
