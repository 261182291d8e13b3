"""Gate reports on disk: the JSON document and, when matplotlib is importable, figures.

:func:`write_report` writes :meth:`GateReport.to_dict` as JSON (non-finite numbers as
the strings ``"inf"``/``"nan"``, so the file is strict JSON). :func:`write_figures` draws
the K-band Strehl (tip-tilt removed) over the science directions, the field residual
time series and the HO modal-residual PSDs per DM; it returns the paths written, none
without matplotlib.
"""

from __future__ import annotations

import json
from pathlib import Path

from morfeo_calib.runner.gate import GateReport


def write_report(report: GateReport, path: str | Path) -> Path:
    """Write the report as JSON to ``path`` (parents created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n")
    return p


def write_figures(report: GateReport, stem: str | Path) -> list[Path]:
    """``<stem>_strehl.png``, ``<stem>_residual.png`` and ``<stem>_modal_psd.png``; []
    without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    m = report.metrics
    dirs = m["directions"]
    out = []

    fig, ax = plt.subplots(figsize=(5, 4.5))
    x = [d["theta_arcsec"][0] for d in dirs]
    y = [d["theta_arcsec"][1] for d in dirs]
    s = [d["strehl_k_tt_removed"] for d in dirs]
    sc = ax.scatter(x, y, c=s, vmin=0.0, vmax=max(max(s), 1e-3), s=80, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="K Strehl (TT removed)")
    ax.set_xlabel("θx [arcsec]")
    ax.set_ylabel("θy [arcsec]")
    ax.set_aspect("equal")
    ax.set_title("passed" if report.passed else "FAILED")
    out.append(_save(plt, fig, stem, "_strehl.png", tight=False))

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(m["time_s"], m["field_wfe_tt_removed_nm_series"], label="closed loop")
    ax.axhline(m["field_open_loop_wfe_tt_removed_nm"], ls="--", c="k", label="open loop")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("field WFE, TT removed [nm]")
    ax.legend()
    out.append(_save(plt, fig, stem, "_residual.png"))

    psd = m.get("modal_psd") or {}
    if psd.get("dms"):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        f = psd["frequency_hz"]
        for name, v in psd["dms"].items():
            ax.loglog(f[1:], v[1:], label=name)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("HO modal residual PSD [m²/Hz]")
        ax.legend()
        out.append(_save(plt, fig, stem, "_modal_psd.png"))
    return out


def _save(plt, fig, stem: Path, suffix: str, tight: bool = True) -> Path:
    p = stem.with_name(stem.name + suffix)
    if tight:
        fig.tight_layout()
    fig.savefig(p, dpi=80)
    plt.close(fig)
    return p
