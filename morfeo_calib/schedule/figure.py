"""The night's update timeline as a figure (``schedule plan --png``).

One row per loop (HO, LO, Ref): each node a bar from the time it is needed to the time
it is superseded, alternately shaded so that switches show, its edge green when the store
holds the node's products and orange when some are missing; the HO nodes' elevation is
drawn over the HO row (right axis). Input: the plan document ``schedule plan --json``
prints (times ISO 8601 UTC), so a figure can be redrawn from a saved plan.
"""

from __future__ import annotations

from datetime import datetime

LOOP_ROWS = ("ref", "lo", "ho")


def _t(iso: str) -> datetime:
    return datetime.fromisoformat(iso.replace("Z", "+00:00"))


def timeline_figure(plan: dict):
    """A matplotlib Figure of the plan document (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 3.6), constrained_layout=True)
    rows = plan["timeline"]
    for y, loop in enumerate(LOOP_ROWS):
        segs = [r for r in rows if r["loop"] == loop]
        for i, r in enumerate(segs):
            t0, t1 = _t(r["needed"]), _t(r["until"])
            width = mdates.date2num(t1) - mdates.date2num(t0)
            edge = "tab:green" if r.get("in_store") else "tab:orange"
            shade = "0.55" if i % 2 else "0.8"
            ax.broken_barh([(mdates.date2num(t0), width)], (y - 0.35, 0.7),
                           facecolors=shade, edgecolors=edge, linewidth=1.2)  # fmt: skip
    ax.set_yticks(range(len(LOOP_ROWS)))
    ax.set_yticklabels(
        [f"{loop.upper()} ({plan['nodes'].get(loop, 0)} nodes)" for loop in LOOP_ROWS]
    )
    ax.set_ylim(-0.6, len(LOOP_ROWS) - 0.4)
    ho = [r for r in rows if r["loop"] == "ho"]
    if ho:
        el = ax.twinx()
        times = [mdates.date2num(_t(r["needed"])) for r in ho]
        el.step(times, [r["conditions"]["elevation_deg"] for r in ho], where="post",
                color="tab:blue", lw=1.2, label="HO node elevation")  # fmt: skip
        el.set_ylabel("HO node elevation [deg]", color="tab:blue")
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%H:%M"))
    ax.set_xlabel("UTC")
    tgt = plan.get("target", {})
    ax.set_title(
        f"Update timeline, night {plan.get('night', '?')}, target RA {tgt.get('ra_deg', 0):g}° "
        f"Dec {tgt.get('dec_deg', 0):g}° (edge: green in store, orange missing)",
        fontsize=9,
    )
    return fig
