"""The gate's margins on correct products: every check's value, threshold and relative
margin, per seed and elevation (issue 18: ≥ 8 seeds at 30°, 45°, 60°, 85°, 0 false
positives), written to ``bench/results/gate_margins.json``.

The mini products are built by the pipeline at the four elevation nodes (into
``--store DIR`` when given and kept there, else a temporary store), then
:func:`~morfeo_calib.runner.gate.validate` runs at each node on each seed with the
configuration's thresholds. The file is rewritten after every run (``complete`` false
until the sweep ends), so that a sweep cut short keeps what it measured. Per check the
summary gives the value range over the runs and the smallest relative margin; per run
the wall time (``gate_s``, under whatever load the machine had: see ``load_average``).

    python -m bench.bench_gate_margins [--seeds 0-7] [--elevations 30,45,60,85] [--store DIR]
                                       [--name gate_margins]
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import tempfile
import time
from pathlib import Path

from bench.common import write_result

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "mini.yaml"
ELEVATIONS = (30.0, 45.0, 60.0, 85.0)
FIELDS = ("name", "value", "threshold", "comparison", "passed", "relative_margin")


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def _summary(runs: list[dict]) -> dict:
    out: dict = {}
    for run in runs:
        for c in run["checks"]:
            s = out.setdefault(
                c["name"],
                {"min": math.inf, "max": -math.inf, "threshold": c["threshold"],
                 "comparison": c["comparison"], "min_relative_margin": math.inf, "failures": 0},
            )  # fmt: skip
            v = c["value"]
            if isinstance(v, int | float) and math.isfinite(v):
                s["min"], s["max"] = min(s["min"], v), max(s["max"], v)
            s["min_relative_margin"] = min(s["min_relative_margin"], c["relative_margin"])
            s["failures"] += 0 if c["passed"] else 1
    return out


def sweep(seeds, elevations, store_dir: str | None = None, name: str = "gate_margins") -> dict:
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.gate import validate
    from morfeo_calib.runner.loop import GATE_STAGES

    cfg = load_config(CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(store_dir or tmp)
        nodes = [{"elevation_deg": float(e)} for e in elevations]
        run_plan(cfg, plan(cfg, default_graph(), store, GATE_STAGES, nodes),
                 store, make_executor(workers=cfg.compute.n_workers))  # fmt: skip
        doc = {
            "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "cores": os.cpu_count(),
            "config": cfg.name,
            "seeds": list(seeds),
            "elevations_deg": list(elevations),
            "complete": False,
            "runs": [],
        }
        for seed in seeds:
            for e in elevations:
                t0 = time.perf_counter()
                r = validate(cfg, store, float(e), seed=int(seed))
                d = r.to_dict()
                doc["runs"].append({
                    "elevation_deg": float(e), "seed": int(seed), "passed": r.passed,
                    "gate_s": time.perf_counter() - t0,
                    "load_average": os.getloadavg()[0],
                    "checks": [{k: c[k] for k in FIELDS} for c in d["checks"]],
                    "reference": d["metrics"].get("reference", {}),
                    "field_wfe_tt_removed_nm": d["metrics"].get("field_wfe_tt_removed_nm"),
                })  # fmt: skip
                doc["false_positives"] = sum(not x["passed"] for x in doc["runs"])
                doc["summary"] = _summary(doc["runs"])
                write_result(name, doc)
        doc["complete"] = True
        write_result(name, doc)
    return doc


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--elevations", default=",".join(f"{e:g}" for e in ELEVATIONS))
    ap.add_argument("--store", default=None)
    ap.add_argument("--name", default="gate_margins", help="result file bench/results/NAME.json")
    a = ap.parse_args(argv)
    return sweep(_seeds(a.seeds), [float(e) for e in a.elevations.split(",")], a.store, a.name)


if __name__ == "__main__":  # pragma: no cover
    main()
