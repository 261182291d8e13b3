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
from morfeo_calib.config.models import Loops
from morfeo_calib.control.analysis import analyze_loops, frequency_responses
from morfeo_calib.control.transfer import from_controller
from morfeo_calib.errors import EXIT_USAGE

from .common import console, fail, handles_errors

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


def _interval(lo: float, hi: float) -> str:
    if math.isnan(lo):
        return "—"
    return f"({_fmt(lo, '.3g')}, {_fmt(hi, '.3g')})"


def _loop_parts(loops: Loops) -> dict:
    return {
        "ho": (loops.ho, loops.ho.controller),
        "lo_tip_tilt": (loops.lo, loops.lo.controller),
        "lo_focus": (loops.lo, loops.lo.focus_controller),
        "ref": (loops.ref, loops.ref.controller),
    }


def _plot(loops: Loops, png: Path) -> None:
    try:
        import matplotlib
    except ImportError:
        fail("--png needs matplotlib: pip install 'morfeo-calib[plot]'", EXIT_USAGE)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_n) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for key, (loop, ctrl) in _loop_parts(loops).items():
        f = np.logspace(math.log10(loop.rate_hz * 1e-6), math.log10(loop.rate_hz / 2), 2000)
        r = frequency_responses(from_controller(ctrl), loop.delay_frames, loop.rate_hz, f)
        label = f"{LABELS[key]} ({loop.rate_hz:g} Hz, d={loop.delay_frames:g})"
        for name, ax in (("rejection", ax_s), ("noise", ax_n)):
            ax.semilogx(f, 20 * np.log10(np.abs(r[name])), label=label)
    ax_s.axhline(20 * math.log10(2.0), color="k", ls=":", lw=1, label="‖S‖∞ = 2 (ESO)")
    for ax, title in ((ax_s, "Rejection |S|"), (ax_n, "Noise transfer |N|")):
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("magnitude [dB]")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    ax_s.set_ylim(bottom=-80)
    ax_n.set_ylim(bottom=-60)
    ax_s.legend(fontsize=8)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


@app.command("analyze")
@handles_errors
def analyze(
    config: Annotated[Path, typer.Option("--config", "-c", help="YAML configuration file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    png: Annotated[
        Path | None, typer.Option("--png", help="Write |S| and |N| versus frequency here.")
    ] = None,
) -> None:
    """‖S‖∞, margins, −3 dB bandwidth and gain limits of the HO, LO and Ref loops."""
    cfg = load_config(config)
    res = analyze_loops(cfg.loops)
    if png is not None:
        _plot(cfg.loops, png)
    if as_json:
        doc = {k: a.to_dict() for k, a in res.items()}
        typer.echo(json.dumps(doc, indent=2, ensure_ascii=False))
        return
    t = Table(title=f"Temporal control — {cfg.name}")
    t.add_column("", no_wrap=True)
    for key in res:
        t.add_column(LABELS[key], justify="right")
    rows = (
        ("rate [Hz]", lambda a: f"{a.rate_hz:g}"),
        ("delay [frames]", lambda a: f"{a.delay_frames:g}"),
        ("gain", lambda a: f"{a.gain:g}"),
        ("‖S‖∞", lambda a: _fmt(a.sensitivity_peak, ".3f")),
        ("gain margin [dB]", lambda a: _fmt(a.gain_margin_db, ".2f")),
        ("phase margin [deg]", lambda a: _fmt(a.phase_margin_deg, ".1f")),
        ("−3 dB bandwidth [Hz]", lambda a: _fmt(a.rejection_bandwidth_hz, ".4g")),
        ("max stable gain", lambda a: _fmt(a.max_stable_gain)),
        ("gains for ‖S‖∞ < 2", lambda a: _interval(a.robust_gain_min, a.robust_gain_max)),
    )
    for label, cell in rows:
        t.add_row(escape(label), *(cell(a) for a in res.values()))
    console.print(t)
    if png is not None:
        console.print(f"wrote {png}")
