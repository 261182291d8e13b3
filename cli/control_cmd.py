"""``morfeo-calib control``: closed-loop analysis of the configured temporal controllers."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from morfeo_calib.config import load_config
from morfeo_calib.config.conditions import configured_elevation
from morfeo_calib.config.models import Loops
from morfeo_calib.control.adapters import analyze_config, loop_transfers
from morfeo_calib.control.adapters import lo_multirate as _lo_multirate
from morfeo_calib.control.analysis import frequency_responses
from morfeo_calib.errors import EXIT_USAGE

from .common import console, fail, handles_errors
from .params import ELEVATION, figure_file

app = typer.Typer(
    help="Analyse the temporal control loops.",
    no_args_is_help=True,
    rich_markup_mode=None,
)


@app.callback()
def _group() -> None:
    """Analyse the temporal control loops (a group, so that ``analyze`` keeps its name)."""


LABELS = {
    "ho": "HO",
    "lo_tip_tilt": "LO tip-tilt",
    "lo_focus": "LO focus",
    "ref": "Ref",
}


def _fmt(x: float, spec: str = ".4g") -> str:
    if isinstance(x, float) and math.isnan(x):
        return "—"
    return format(x, spec)


def _bandwidth(a) -> str:
    """The −3 dB bandwidth cell: none for an unstable closed loop (it rejects nothing)."""
    return _fmt(a.rejection_bandwidth_hz, ".4g") if a.stable else "— (unstable)"


def _interval(lo: float, hi: float) -> str:
    if math.isnan(lo):
        return "—"
    return f"({_fmt(lo, '.3g')}, {_fmt(hi, '.3g')})"


def _intervals(ivs) -> str:
    return " ∪ ".join(_interval(lo, hi) for lo, hi in ivs) or "none"


def _plot(loops: Loops, png: Path, lo_multirate: bool) -> None:
    try:
        import matplotlib
    except ImportError:
        fail("--png needs matplotlib: pip install 'morfeo-calib[plot]'", EXIT_USAGE)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = loop_figure(loops, lo_multirate)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


def loop_figure(loops: Loops, lo_multirate: bool):
    """|S| and |N| of every configured loop versus frequency, on the useful band."""
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_n) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    transfers = loop_transfers(loops, lo_multirate=lo_multirate)
    # the useful band: from a thousandth of the slowest loop's rate (well below every
    # loop's bandwidth, where |S| has reached its integrator slope) to the fastest Nyquist
    rates = [rate for _, _, rate in transfers.values()]
    f_lo, f_hi = min(rates) / 1000.0, max(rates) / 2.0
    for key, (tf, d, rate) in transfers.items():
        f = np.logspace(math.log10(f_lo), math.log10(rate / 2), 2000)
        r = frequency_responses(tf, d, rate, f)
        label = f"{LABELS[key]} ({rate:g} Hz, d={d:g})"
        for name, ax in (("rejection", ax_s), ("noise", ax_n)):
            ax.semilogx(f, 20 * np.log10(np.abs(r[name])), label=label)
    ax_s.axhline(20 * math.log10(2.0), color="k", ls=":", lw=1, label="‖S‖∞ = 2 (ESO)")
    for ax, title in ((ax_s, "Rejection |S|"), (ax_n, "Noise transfer |N|")):
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("magnitude [dB]")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(f_lo, f_hi)
    ax_s.set_ylim(bottom=-80)
    ax_n.set_ylim(bottom=-60)
    ax_s.legend(fontsize=8)
    return fig


def _products_analysis(cfg, store: Path, elevation: float | None) -> dict:
    """The multivariable analysis of the store's loop products (runner/loop_analysis.py)."""
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import load_products
    from morfeo_calib.runner.loop_analysis import analyze_products

    elev = configured_elevation(cfg) if elevation is None else elevation
    products = load_products(cfg, Store(store, create=False), elev)
    return {k: a for k, a in analyze_products(cfg, products).items()}


def _print_products(res: dict, name: str) -> None:
    t = Table(title=f"Loops the products close (loop matrix diagonalised) — {name}")
    t.add_column("", no_wrap=True)
    for key in res:
        t.add_column(LABELS[key], justify="right")
    rows = (
        ("modes", lambda a: str(a.loop_gains.size)),
        ("loop gain Re min", lambda a: _fmt(float(a.loop_gains.real.min()), ".4g")),
        ("loop gain Re max", lambda a: _fmt(float(a.loop_gains.real.max()), ".4g")),
        ("max |Im loop gain|", lambda a: _fmt(float(abs(a.loop_gains.imag).max()), ".3g")),
        ("worst-mode ‖S‖∞", lambda a: _fmt(a.worst_sensitivity_peak, ".3f")),
        ("scalar ‖S‖∞ (gain 1)", lambda a: _fmt(a.scalar_sensitivity_peak, ".3f")),
        ("modes ‖S‖∞ > limit", lambda a: f"{a.n_above_limit} (limit {a.sensitivity_limit:g})"),
        ("unstable modes", lambda a: str(a.n_unstable)),
        ("eigenvector condition", lambda a: _fmt(a.eigenvector_condition, ".3g")),
    )
    for label, cell in rows:
        t.add_row(escape(label), *(cell(a) for a in res.values()))
    console.print(t)


@app.command("analyze")
@handles_errors
def analyze(
    config: Annotated[Path, typer.Option("--config", "-c", help="YAML configuration file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    png: Annotated[
        Path | None,
        typer.Option(
            "--png",
            help="Write |S| and |N| versus frequency here (.png, .pdf, .svg, …).",
            callback=figure_file,
        ),
    ] = None,
    store: Annotated[
        Path | None,
        typer.Option("--store", help="Also analyse the loops this store's products close."),
    ] = None,
    elevation: Annotated[
        float | None,
        typer.Option("--elevation", help="Products' elevation [deg].", callback=ELEVATION),
    ] = None,
) -> None:
    """‖S‖∞, margins, −3 dB bandwidth, noise variance gain and gain limits of the HO, LO
    and Ref loops as the runner closes them; with ``--store``, the multivariable analysis
    of the products (per-mode loop gains, worst-mode ‖S‖∞, unstable modes)."""
    cfg = load_config(config)
    res = analyze_config(cfg)
    prod = _products_analysis(cfg, store, elevation) if store is not None else None
    if png is not None:
        _plot(cfg.loops, png, _lo_multirate(cfg))
    if as_json:
        doc = {k: a.to_dict() for k, a in res.items()}
        if prod is not None:
            doc["products"] = {k: a.to_dict() for k, a in prod.items()}
        typer.echo(json.dumps(doc, indent=2, ensure_ascii=False))
        return
    t = Table(title=f"Temporal control — {cfg.name}")
    t.add_column("", no_wrap=True)
    for key in res:
        t.add_column(LABELS[key], justify="right")
    lim = f"{cfg.validation.max_sensitivity_peak:g}"
    rows = (
        ("rate [Hz]", lambda a: f"{a.rate_hz:g}"),
        ("delay [frames]", lambda a: f"{a.delay_frames:g}"),
        ("gain", lambda a: f"{a.gain:g}"),
        ("closed loop", lambda a: "stable" if a.stable else "UNSTABLE"),
        ("‖S‖∞", lambda a: _fmt(a.sensitivity_peak, ".3f")),
        ("gain margin [dB]", lambda a: _fmt(a.gain_margin_db, ".2f")),
        ("phase margin [deg]", lambda a: _fmt(a.phase_margin_deg, ".1f")),
        ("−3 dB bandwidth [Hz]", _bandwidth),
        ("noise variance gain", lambda a: _fmt(a.noise_variance_gain, ".4g")),
        ("max stable gain", lambda a: _fmt(a.max_stable_gain)),
        ("stable gains", lambda a: _interval(a.min_stable_gain, a.max_stable_gain)),
        (f"gains for ‖S‖∞ < {lim}", lambda a: _interval(a.robust_gain_min, a.robust_gain_max)),
        (f"all bands ‖S‖∞ < {lim}", lambda a: _intervals(a.robust_gain_intervals)),
    )
    for label, cell in rows:
        t.add_row(escape(label), *(cell(a) for a in res.values()))
    console.print(t)
    unstable = [LABELS[k] for k, a in res.items() if not a.stable]
    if unstable:
        console.print(
            f"unstable closed loop: {', '.join(unstable)} (no −3 dB bandwidth: an unstable "
            "loop rejects no disturbance)",
            soft_wrap=True,
        )
    if _lo_multirate(cfg):
        console.print(
            f"LO tip-tilt: inside the complementary filter, g_track = "
            f"{cfg.loops.lo.tracking_gain:g}",
            soft_wrap=True,
        )
    if prod is not None:
        _print_products(prod, cfg.name)
    if png is not None:
        console.print(f"wrote {png}")
