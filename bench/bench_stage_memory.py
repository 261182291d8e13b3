"""Per-stage peak memory of one node build against the plan's estimates.

The build of every product of the MORFEO configuration scaled by ``k`` in linear size
(:func:`bench.bench_runner.scaled_config`, default ``k = 0.5``), in this process, serial
executor, into a temporary store. At each stage's start the process's peak-RSS counter
is reset (Linux: ``5`` written to ``/proc/self/clear_refs`` resets ``VmHWM``); at its end
``VmHWM`` is that stage's peak. Figures (``bench/results/stage_memory.json``), per stage
(products of a fan-out summed in seconds, maxima in memory):

* ``rss_start_gib``: the resident memory when the stage starts (the interpreter, the
  products the build still holds for later readers, the stage's own inputs);
* ``peak_gib``: the stage's peak; ``increment_gib = peak − start`` is its own work;
* ``plan_gib``: the plan's estimate (``build --dry-run``: the stage's inputs, work and
  output), to be compared with ``peak_gib`` less the interpreter's baseline.

``node_peak_gib`` is the largest stage peak and ``node_peak_stage`` its stage. About 8 min
of both cores at ``k = 0.5`` (``MORFEO_STAGE_MEMORY_SCALE``); opt-in (``python -m bench.run
stage_memory``).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from bench.bench_runner import scaled_config
from bench.common import write_result
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store

OPT_IN = True
SCALE = float(os.environ.get("MORFEO_STAGE_MEMORY_SCALE", "0.5"))
GIB = 2.0**30


def _status_gib(field: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field):
                return int(line.split()[1]) * 1024.0 / GIB
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


def stage_table(rows: list[dict]) -> dict[str, dict]:
    """Per stage: products, seconds summed, the largest start / peak / plan figures."""
    out: dict[str, dict] = {}
    for r in rows:
        s = out.setdefault(
            r["stage"],
            {"products": 0, "s": 0.0, "rss_start_gib": 0.0, "peak_gib": 0.0, "plan_gib": 0.0,
             "increment_gib": 0.0},
        )  # fmt: skip
        s["products"] += 1
        s["s"] += r["s"]
        for k in ("rss_start_gib", "peak_gib", "plan_gib"):
            s[k] = max(s[k], r[k])
        s["increment_gib"] = max(s["increment_gib"], r["peak_gib"] - r["rss_start_gib"])
    return out


def main() -> dict:
    cfg = scaled_config(SCALE)
    rows: list[dict] = []
    state: dict = {}

    def listener(event, item, info):
        if event == "start":
            _reset_peak()
            state["start"] = _status_gib("VmRSS:")
        elif event == "done":
            rows.append(
                {
                    "stage": item.stage.name,
                    "s": float(info["seconds"]),
                    "rss_start_gib": state["start"],
                    "peak_gib": _status_gib("VmHWM:"),
                    "plan_gib": item.stage.cost(cfg, item.conditions).memory_bytes / GIB,
                }
            )

    load_before = os.getloadavg()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stage_memory_") as d:
        store = Store(Path(d))
        items = plan(cfg, default_graph(), store)
        run_plan(cfg, items, store, make_executor(serial=True), listener)
    per = stage_table(rows)
    top = max(per, key=lambda k: per[k]["peak_gib"])
    out = {
        "config": f"data/configs/morfeo.yaml scaled by {SCALE:g} (bench_runner.scaled_config)",
        "load_average_before_1_5_15min": list(load_before),
        "load_average_after_1_5_15min": list(os.getloadavg()),
        "build_s": time.perf_counter() - t0,
        "node_peak_gib": per[top]["peak_gib"],
        "node_peak_stage": top,
        "per_stage": per,
    }
    write_result("stage_memory", out)
    return out


if __name__ == "__main__":
    print(main())
