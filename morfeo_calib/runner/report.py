"""Gate reports on disk: the JSON document and, when matplotlib is importable, figures.

:func:`write_report` writes :meth:`GateReport.to_dict` as JSON (non-finite numbers as
the strings ``"inf"``/``"nan"``, so the file is strict JSON). :func:`gate_figures` draws
what a person looks at, every figure titled with the configuration, the elevation, the
seed and the verdict:

* ``_strehl``: the K-band (2.2 µm) Maréchal Strehl, tip-tilt removed, at each science
  direction (filled: inside the science field the checks average over; open: outside),
  the science field's edge, and the guide stars (LGS ★, NGS ▲) of the configuration when
  it is given;
* ``_residual``: the field residual time series (tip-tilt removed) against the open loop,
  with the settling cut (frames before it are not averaged) drawn and stated;
* ``_modal_psd``: the HO modal-residual PSD per DM.

:func:`write_figures` saves them as ``<stem><suffix>.png``; it returns the paths written,
none without matplotlib.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from morfeo_calib.runner.gate import GateReport
from morfeo_calib.runner.science import K_BAND_M
from morfeo_calib.units import ARCSEC


def write_report(report: GateReport, path: str | Path) -> Path:
    """Write the report as JSON to ``path`` (parents created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n")
    return p


def figure_title(report: GateReport, what: str) -> str:
    """``<what> — <config>, elevation <e>°, seed <s>: passed|FAILED``."""
    run = report.run
    verdict = "passed" if report.passed else "FAILED"
    elevation = float(run.get("elevation_deg", math.nan))
    return (
        f"{what} — {run.get('config', '?')}, elevation {elevation:g}°, "
        f"seed {run.get('seed', '?')}: {verdict}"
    )


def _guide_stars(cfg) -> list[tuple[str, str, float, float]]:
    from morfeo_calib.config.derived import lgs_sources, ngs_sources

    return [
        (s.name, s.kind, s.theta_x / ARCSEC, s.theta_y / ARCSEC)
        for s in lgs_sources(cfg) + ngs_sources(cfg)
    ]


def gate_figures(report: GateReport, cfg=None) -> dict:
    """The gate's figures (module docstring) as ``{suffix: matplotlib Figure}``; ``{}``
    without matplotlib or without a loop run. ``cfg``: the configuration, for the guide
    stars and the science field (left out when ``None``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return {}
    m = report.metrics
    if not m or "directions" not in m:
        return {}
    figs = {"_strehl.png": _strehl_figure(plt, report, cfg)}
    figs["_residual.png"] = _residual_figure(plt, report)
    psd = m.get("modal_psd") or {}
    if psd.get("dms"):
        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        f = psd["frequency_hz"]
        for name, v in psd["dms"].items():
            ax.loglog(f[1:], v[1:], label=name)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("HO modal residual PSD [m²/Hz]")
        ax.set_title(figure_title(report, "HO modal residual"), fontsize=9)
        ax.legend()
        fig.tight_layout()
        figs["_modal_psd.png"] = fig
    return figs


def _strehl_figure(plt, report: GateReport, cfg):
    dirs = report.metrics["directions"]
    fig, ax = plt.subplots(figsize=(6.2, 5.4))
    vmax = max(max(d["strehl_k_tt_removed"] for d in dirs), 1e-3)
    norm = plt.Normalize(0.0, vmax)
    for inside in (True, False):
        sel = [d for d in dirs if bool(d.get("in_field", True)) is inside]
        if not sel:
            continue
        x = [d["theta_arcsec"][0] for d in sel]
        y = [d["theta_arcsec"][1] for d in sel]
        colours = plt.cm.viridis(norm([d["strehl_k_tt_removed"] for d in sel]))
        if inside:
            ax.scatter(x, y, c=colours, s=80, label="science (in field)")
        else:
            ax.scatter(x, y, s=80, facecolors="none", edgecolors=colours, linewidths=1.5,
                       label="science (outside field)")  # fmt: skip
    sm = plt.cm.ScalarMappable(norm=norm, cmap="viridis")
    fig.colorbar(sm, ax=ax, label=f"Strehl at {K_BAND_M * 1e6:g} µm (TT removed)")
    if cfg is not None:
        r = cfg.telescope.science_fov_arcsec / 2.0
        t = [2 * math.pi * k / 180 for k in range(181)]
        ax.plot([r * math.cos(a) for a in t], [r * math.sin(a) for a in t], "k:", lw=1,
                label=f"science field ⌀{2 * r:g}″")  # fmt: skip
        for kind, marker, colour, label in (("lgs", "*", "tab:orange", "LGS"),
                                            ("ngs", "^", "tab:red", "NGS")):  # fmt: skip
            stars = [g for g in _guide_stars(cfg) if g[1] == kind]
            if stars:
                ax.scatter([g[2] for g in stars], [g[3] for g in stars], marker=marker,
                           s=140, c=colour, edgecolors="k", label=label)  # fmt: skip
                for name, _, gx, gy in stars:
                    ax.annotate(name, (gx, gy), textcoords="offset points", xytext=(4, 4),
                                fontsize=7)  # fmt: skip
    ax.set_xlabel("θx [arcsec]")
    ax.set_ylabel("θy [arcsec]")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(figure_title(report, f"Strehl at {K_BAND_M * 1e6:g} µm"), fontsize=9)
    return fig


def _residual_figure(plt, report: GateReport):
    m = report.metrics
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    t = m["time_s"]
    ax.plot(t, m["field_wfe_tt_removed_nm_series"], label="closed loop")
    ax.axhline(m["field_open_loop_wfe_tt_removed_nm"], ls="--", c="k", label="open loop")
    settle = m.get("settle_frames")
    rate = report.run.get("rate_hz")
    if settle is not None and rate:
        t_cut = float(settle) / float(rate)
        label = f"settling cut: {int(settle)} frames ({t_cut:g} s), averaged after"
        ax.axvline(t_cut, c="tab:red", ls=":", label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("field WFE, TT removed [nm]")
    ax.legend(fontsize=7)
    ax.set_title(figure_title(report, "Field residual"), fontsize=9)
    fig.tight_layout()
    return fig


def write_figures(report: GateReport, stem: str | Path, cfg=None) -> list[Path]:
    """Save :func:`gate_figures` as ``<stem>_strehl.png``, ``<stem>_residual.png`` and
    ``<stem>_modal_psd.png``; the paths written ([] without matplotlib)."""
    figs = gate_figures(report, cfg)
    if not figs:
        return []
    import matplotlib.pyplot as plt

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for suffix, fig in figs.items():
        p = stem.with_name(stem.name + suffix)
        fig.savefig(p, dpi=80)
        plt.close(fig)
        out.append(p)
    return out
