"""``morfeo-calib validate``: the products of a store in closed loop on the runner."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.table import Table

from morfeo_calib.config import load_config
from morfeo_calib.config.conditions import configured_elevation
from morfeo_calib.errors import MorfeoError, ValidationFailed
from morfeo_calib.products.store import Store

from .common import MAX_SEED, check_number, check_writable_file, console, handles_errors

if TYPE_CHECKING:  # the runner (scipy.signal, …) is imported when a command runs
    from morfeo_calib.runner.gate import GateReport


def print_report(report: GateReport) -> None:
    t = Table(title="Validation gate")
    for col in ("check", "value", "threshold", "margin", "result"):
        t.add_column(col)
    for c in report.checks:
        t.add_row(
            c.name,
            f"{c.value:.4g}",
            f"{c.comparison} {c.threshold:.4g}",
            f"{100 * c.relative_margin:.0f} %" if abs(c.relative_margin) < 1e6 else "-",
            "[green]pass[/]" if c.passed else "[bold red]FAIL[/]",
        )
    console.print(t)
    print_coverage(report)
    m = report.metrics
    if not m:
        console.print("the closed loop was not run: an algebraic check failed")
        return
    console.print(
        f"field WFE TT-removed {m['field_wfe_tt_removed_nm']:.0f} nm "
        f"(open loop {m['field_open_loop_wfe_tt_removed_nm']:.0f} nm), "
        f"total {m['field_wfe_nm']:.0f} nm (open loop {m['field_open_loop_wfe_nm']:.0f} nm)"
    )


def _conditions(conds: dict) -> str:
    def short(v):
        if isinstance(v, list) and all(isinstance(x, bool) for x in v):
            return "".join("1" if x else "0" for x in v)
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ", ".join(f"{k}={short(v)}" for k, v in conds.items()) or "-"


def print_coverage(report: GateReport, shown: int = 4) -> None:
    """Per product of the node judged: its type, key, conditions and the checks that read
    it (``shown`` names, then how many more); a product the RTC reads that no declared
    check judged is marked UNJUDGED (the check ``products_unjudged`` fails)."""
    if not report.coverage:
        return
    t = Table(title="Gate coverage (the checks that read each product)")
    t.add_column("product")
    t.add_column("key", no_wrap=True, min_width=12)  # the key prefix stays whole
    t.add_column("conditions")
    t.add_column("checks", ratio=1)
    t.add_column("verdict", no_wrap=True)
    for key, c in report.coverage.items():
        names = c["checks"]
        more = f" +{len(names) - shown} more" if len(names) > shown else ""
        if c["read_by_rtc"] is False:
            verdict = "not read by the RTC"
        else:
            verdict = "[green]judged[/]" if c["judged"] else "[bold red]UNJUDGED[/]"
        t.add_row(
            c["stage"] or c["product"],
            key[:12],
            _conditions(c["conditions"]),
            (", ".join(names[:shown]) + more) or "-",
            verdict,
        )
    console.print(t)


def execute(
    config: Path,
    store: Path,
    elevation: float | None = None,
    seed: int = 0,
    steps: int | None = None,
    report_path: Path | None = None,
    accept_unverified: bool = False,
    degraded_patterns: str | None = None,
) -> GateReport:
    """Run the gate; write the report when asked; raise ValidationFailed on a failure.

    Thresholds, run length and the runner's true DM placement come from the
    configuration's ``validation`` section; ``steps`` (``--steps``) overrides its steps,
    ``degraded_patterns`` (``--degraded-patterns``) its ``degraded_patterns``.
    """
    from morfeo_calib.config.models import Validation
    from morfeo_calib.misregistration.apply import (
        EstimateRefused,
        effective_config,
        stale_products,
    )
    from morfeo_calib.runner.gate import validate

    check_number("--elevation", elevation, 10.0, 90.0, low_open=True, unit="°")
    check_number("--seed", seed, 0, MAX_SEED)
    bounds = {m.__class__.__name__: m for m in Validation.model_fields["steps"].metadata}
    lo = getattr(bounds.get("Ge"), "ge", 1)
    hi = getattr(bounds.get("Le"), "le", 10**6)
    check_number("--steps", steps, lo, hi)
    from morfeo_calib.runner.degraded_checks import SELECTIONS

    if degraded_patterns is not None and degraded_patterns not in SELECTIONS:
        raise MorfeoError(
            f"--degraded-patterns {degraded_patterns!r} is not one of {', '.join(SELECTIONS)}"
        )
    if report_path is not None:
        check_writable_file("--report", report_path)
    products = Store(store, create=False)
    # the products build made: the newest mis-registration estimate, when applicable
    configured = load_config(config)
    cfg, notes = effective_config(configured, products, accept_unverified=accept_unverified)
    from morfeo_calib.pupil.apply import effective_config as pupil_config

    cfg, pupil_notes = pupil_config(cfg, products, accept_unverified=accept_unverified)
    for n in pupil_notes:
        console.print(f"{'[yellow]pupil[/]' if n.applied else 'pupil'} {n.describe()}")
    applied = [n for n in notes if n.applied]
    if any(n.applied for n in pupil_notes) and not applied:
        el = configured_elevation(cfg) if elevation is None else elevation
        missing = stale_products(configured, cfg, products, el)
        if missing:
            console.print(
                f"[yellow]warning[/]: the store lacks the products built with the pupil "
                f"estimate ({', '.join(missing)}): validate tests products older than the "
                "applied estimate; run build first"
            )
    if applied:
        el = configured_elevation(cfg) if elevation is None else elevation
        missing = stale_products(configured, cfg, products, el)
        if missing:
            for n in applied:
                console.print(
                    f"misregistration {n.describe().replace('(applied)', '(applied by build)')}"
                    ", its products not built yet"
                )
            console.print(
                f"[yellow]warning[/]: the store lacks the products built with this estimate "
                f"({', '.join(missing)}): validate tests products older than the applied "
                "estimate; run build first"
            )
        else:
            for n in applied:
                console.print(f"misregistration {n.describe()}")
    for n in notes:
        if isinstance(n, EstimateRefused):
            console.print(f"[yellow]misregistration[/] {n.describe()}")
    report = validate(cfg, products, elevation, seed, steps, degraded_patterns=degraded_patterns)
    print_report(report)
    if report_path is not None:
        from morfeo_calib.runner.report import write_figures, write_report

        write_report(report, report_path)
        stem = report_path.with_suffix("")
        figs = write_figures(report, stem, cfg) if "directions" in report.metrics else []
        console.print(f"report written to {report_path}" + "".join(f", {f}" for f in figs))
    if not report.passed:
        raise ValidationFailed(
            "validation gate failed: " + "; ".join(c.describe() for c in report.failed)
        )
    console.print("[green]ok[/] every check of the validation gate passed")
    return report


def register(app: typer.Typer) -> None:
    @app.command("validate")
    @handles_errors
    def validate_cmd(
        config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
        store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
        elevation: float = typer.Option(None, "--elevation", help="Elevation [deg]."),
        seed: int = typer.Option(0, "--seed", help="Seed of the runner's screens and noise."),
        steps: int = typer.Option(
            None, "--steps", help="Loop frames (default: the config's validation.steps)."
        ),
        report: Path = typer.Option(None, "--report", help="Write the JSON report here."),
        accept_unverified: bool = typer.Option(
            False,
            "--accept-unverified",
            help="Test the products built with unverified estimates applied (as build "
            "--accept-unverified made them).",
        ),
        degraded_patterns: str = typer.Option(
            None,
            "--degraded-patterns",
            help="Degraded LGS patterns run in closed loop with their WFSs inhibited: "
            "rotate (one one-missing pattern, the seed's), one_missing, all or none "
            "(default: the config's validation.degraded_patterns; every stored pattern is "
            "checked algebraically whatever this says).",
        ),
    ) -> None:
        """Run the store's HO products in closed loop on the runner; exit 1 if a check fails."""
        execute(config, store, elevation, seed, steps, report, accept_unverified, degraded_patterns)
