"""One full MORFEO node built and validated end to end (``data/configs/morfeo.yaml``).

``morfeo-calib build --config data/configs/morfeo.yaml`` into a fresh store, then
``morfeo-calib validate`` on it, each in a child process under ``/usr/bin/time -v``
(wall time and the child's peak RSS), with SGEMM/DGEMM rates measured in the same run just
before. Figures (``bench/results/fullnode.json``; the measured keys are also written into
``fullset.json``):

* ``node_wall_s``, ``node_peak_rss_gib``: the build of every product of one elevation node
  (the node-independent ones included: a fresh store);
* ``node_gflop`` (the plan's FLOP count) and ``achieved_gflops = node_gflop / node_wall_s``;
* ``per_stage_s``: wall seconds per stage, summed over its products (the build's own
  ``built in`` lines);
* ``gate_full_s``, ``gate_full_peak_gib``: the closed-loop gate on the built products
  (exit status and every check's verdict in ``gate``).

About an hour of both cores and ~35 GB of disk: run alone (``python -m bench.run
fullnode``), on a machine otherwise idle; the load average before and after is recorded.
Environment: ``MORFEO_FULLNODE_STORE`` (default: a temporary directory, removed after),
``MORFEO_FULLNODE_VALIDATE=0`` to skip the gate.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.bench_fullset import CONFIG, MEASURED_KEYS, gemm_rate, plan_figures
from bench.common import RESULTS, write_result
from morfeo_calib.config import load_config

#: Not part of a plain ``make bench``: ``python -m bench.run fullnode``.
OPT_IN = True

_BUILT = re.compile(r"^(?P<stage>[a-z_]+)\s.*built in (?P<s>[0-9.]+) s", re.MULTILINE)
_RSS = re.compile(r"Maximum resident set size \(kbytes\):\s*(\d+)")
_WALL = re.compile(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\):\s*([0-9:.]+)")


def stage_seconds(text: str) -> dict[str, dict]:
    """``{stage: {"products": n, "s": seconds}}`` from a build's ``built in`` lines
    (progress redraws — carriage returns — folded into lines first)."""
    out: dict[str, dict] = defaultdict(lambda: {"products": 0, "s": 0.0})
    for m in _BUILT.finditer(text.replace("\r", "\n")):
        out[m["stage"]]["products"] += 1
        out[m["stage"]]["s"] += float(m["s"])
    return dict(out)


def time_v(text: str) -> tuple[float | None, float | None]:
    """``(wall s, peak RSS GiB)`` from ``/usr/bin/time -v`` output."""
    rss = _RSS.search(text)
    wall = _WALL.search(text)
    seconds = None
    if wall:
        parts = [float(x) for x in wall.group(1).split(":")]
        seconds = sum(p * 60.0**i for i, p in enumerate(reversed(parts)))
    return seconds, (int(rss.group(1)) / 2**20 if rss else None)


def _timed(args: list[str], log: Path) -> tuple[int, float, float | None, str]:
    """Run ``args`` under ``/usr/bin/time -v``; ``(rc, wall s, peak GiB, output)``."""
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.call(["/usr/bin/time", "-v", *args], stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    text = log.read_text(errors="replace")
    return rc, wall, time_v(text)[1], text


def figures(build_text: str, build_wall: float, build_peak: float | None, cfg) -> dict:
    plan = plan_figures(cfg)
    per = stage_seconds(build_text)
    return {
        "node_wall_s": build_wall,
        "node_peak_rss_gib": build_peak,
        "node_gflop": plan["node_gflop"],
        "achieved_gflops": plan["node_gflop"] / build_wall,
        "products_built": sum(v["products"] for v in per.values()),
        "per_stage_s": per,
        "per_stage_plan": plan["per_stage"],
    }


def gate_figures(text: str, wall: float, peak: float | None, rc: int, report: Path) -> dict:
    doc = json.loads(report.read_text()) if report.exists() else {}
    return {
        "gate_full_s": wall,
        "gate_full_peak_gib": peak,
        "gate_full_exit": rc,
        "gate": doc,
        "gate_tail": text[-4000:] if not doc else None,
    }


def build_and_validate(config: Path, root: Path, *, validate: bool = True) -> dict:
    """Build ``config`` into a fresh ``root/store`` and (``validate``) run the gate on it,
    each in a child process under ``/usr/bin/time -v``; SGEMM/DGEMM rates measured just
    before, in the same run. Returns the figures (module docstring)."""
    cfg = load_config(config)
    exe = str(Path(sys.executable).with_name("morfeo-calib"))
    store = root / "store"
    if store.exists():
        shutil.rmtree(store)
    load_before = os.getloadavg()
    sgemm, dgemm = gemm_rate(np.float32), gemm_rate(np.float64)
    cmd = [exe, "build", "--config", str(config), "--store", str(store)]
    rc, wall, peak, text = _timed(cmd, root / "build.log")
    out: dict = {
        "load_average_before_1_5_15min": list(load_before),
        "gemm_gflops": sgemm,
        "dgemm_gflops": dgemm,
        "build_exit": rc,
        **figures(text, wall, peak, cfg),
    }
    if rc != 0:
        out["build_tail"] = text[-4000:]
    if rc == 0 and validate:
        report = root / "gate.json"
        vcmd = [exe, "validate", "--config", str(config), "--store", str(store)]
        vrc, vwall, vpeak, vtext = _timed([*vcmd, "--report", str(report)], root / "gate.log")
        out.update(gate_figures(vtext, vwall, vpeak, vrc, report))
    out["load_average_after_1_5_15min"] = list(os.getloadavg())
    return out


def main() -> dict:
    keep = os.environ.get("MORFEO_FULLNODE_STORE")
    root = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="fullnode_"))
    validate = os.environ.get("MORFEO_FULLNODE_VALIDATE", "1") != "0"
    out = {
        "config": "data/configs/morfeo.yaml",
        **build_and_validate(CONFIG, root, validate=validate),
    }
    write_result("fullnode", out)
    merge_into_fullset(out)
    if not keep:
        shutil.rmtree(root, ignore_errors=True)
    return out


def merge_into_fullset(node: dict) -> None:
    """Write the measured node keys into ``fullset.json`` (its plan figures stay)."""
    path = RESULTS / "fullset.json"
    if not path.exists():
        return
    doc = json.loads(path.read_text())
    doc.update({k: node[k] for k in MEASURED_KEYS if k in node})
    doc["node_measured"] = "fullnode.json (same build: gemm rates, load, per-stage seconds)"
    path.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    print(main())
