"""The cost of one full MORFEO node (``data/configs/morfeo.yaml``), from its plan.

Figures (``bench/results/fullset.json``), all from this run:

* the plan of one elevation node (``build --dry-run``): ``node_gflop`` (every product
  of the node, the node-independent ones included), ``node_peak_stage_gib`` (the
  largest stage estimate: inputs, outputs and work arrays), per stage; and, for
  comparison, the plan recorded at commit bedf7f6 (before the update path was recast);
* ``gemm_gflops``: float32 GEMM (the configured dtype) and ``dgemm_gflops`` (float64:
  the small per-pattern Cholesky, solve and the POLC ``H`` are float64), measured here;
* ``node_wall_s_predicted``: a **prediction**, not a measured build — every float32
  flop at the measured SGEMM rate and every float64 flop at the DGEMM rate (a lower
  bound: I/O, the TTF filters and memory-bound steps are not in it);
  ``node_wall_s_predicted_all_sgemm`` puts every flop at the SGEMM rate;
* ``degraded_speedup``: one pattern (one LGS missing), direct MMSE solve
  (``R_K`` then ``L R_K``, what the pipeline did before the update) against the update,
  float32, same run, at a reduced size with the MORFEO proportions
  (:mod:`bench.bench_degraded`); ``degraded_speedup_vs_projected_direct`` against the
  cheapest direct route (``L N_K⁻¹`` first); the same for two LGS missing.

The full-scale node build itself (``morfeo-calib build --config
data/configs/morfeo.yaml``) is not run here: about half an hour of both cores.
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench import bench_degraded as bd
from bench.common import RESULTS, peak_rss_mib, write_result
from morfeo_calib.config import load_config
from morfeo_calib.pipeline.build import elevation_nodes, plan
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.tomography.stage import lgs_sizes, lgs_slope_counts

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "morfeo.yaml"

#: ``build --dry-run`` of morfeo.yaml at commit bedf7f6 [GFLOP] (one node, 71 products).
BEFORE_GFLOP = {
    "reconstructor": 148010.21,
    "slope_space_matrix": 101825.98,
    "degraded_reconstructor": 21 * 9992.60,
    "degraded_command_matrix": 21 * 7193.15,
    "command_matrix": 16509.83,
    "total": 635414.4,
    "products": 71,
    "peak_stage_gib": 15.38,
}

# reduced size for the one-pattern speedup, in the MORFEO proportions (slopes/modes ≈
# 1.13, DM modes/slopes ≈ 0.16): 6 × 1398 slopes, 7400 layer modes, 1360 DM modes
S_SMALL, N_SMALL, Q_SMALL = bd.morfeo_proportions(7400)


class _Empty:
    def has(self, key: str) -> bool:
        return False


def _float64_flops(cfg, present) -> float:
    """The float64 part of one degraded pattern: the POLC ``H = I − Mc_K D_DM,K``
    (the Cholesky and solve of ``Ŝ`` run in float32 when ``κ(Ŝ)`` allows: MORFEO
    λ_min ≈ 0.2–0.4)."""
    sizes = lgs_slope_counts(cfg)
    _, _, r, _ = lgs_sizes(cfg)
    nm = sum(s for s, ok in zip(sizes, present, strict=True) if not ok)
    k = sum(sizes) - nm
    return 2 * r * r * k


def plan_figures(cfg) -> dict:
    items = plan(cfg, default_graph(), _Empty(), None, elevation_nodes(cfg))
    per_stage: dict = defaultdict(lambda: {"products": 0, "gflop": 0.0, "peak_gib": 0.0})
    f64 = 0.0
    for it in items:
        s = per_stage[it.stage.name]
        s["products"] += 1
        s["gflop"] += it.estimate.flops / 1e9
        s["peak_gib"] = max(s["peak_gib"], it.estimate.memory_bytes / 2**30)
        if it.stage.name == "degraded_command_matrix":
            f64 += _float64_flops(cfg, it.conditions["lgs_validity"])
    total = sum(s["gflop"] for s in per_stage.values())
    return {
        "products": len(items),
        "node_gflop": total,
        "node_gflop_float64": f64 / 1e9,
        "node_peak_stage_gib": max(s["peak_gib"] for s in per_stage.values()),
        "per_stage": dict(per_stage),
        "nodes": [dict(n) for n in elevation_nodes(cfg)],
    }


def gemm_rate(dtype, n: int = 4096, repeats: int = 3) -> float:
    """Best of ``repeats`` square GEMMs [GFLOP/s]."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(dtype)
    b = rng.standard_normal((n, n)).astype(dtype)
    a @ b  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9


def degraded_figures() -> dict:
    d, parts, prior_inv, left = bd.problem(S_SMALL, N_SMALL, Q_SMALL, dtype=np.float32)
    _, q, blocks, t_nominal, t_b = bd.nominal(d, parts, prior_inv, left)
    pats = {f"{k}_missing": bd.one_pattern(d, parts, prior_inv, left, q, blocks, k) for k in (1, 2)}
    return {
        "size": {"slopes": d.shape[0], "layer_modes": N_SMALL, "dm_modes": Q_SMALL},
        "dtype": "float32",
        "nominal_s": t_nominal,
        "slope_space_matrix_s": t_b,
        "one_pattern": pats,
    }


MEASURED_KEYS = (
    "node_wall_s",
    "node_peak_rss_gib",
    "achieved_gflops",
    "gate_full_s",
    "gate_full_peak_gib",
)


def measured_node() -> dict:
    """The measured full-node keys of ``fullnode.json`` (:mod:`bench.bench_fullnode`, an
    hour-long build run on its own), carried into ``fullset.json`` with where they come
    from; nothing when that file is absent."""
    path = RESULTS / "fullnode.json"
    if not path.exists():
        return {}
    node = json.loads(path.read_text())
    out = {k: node[k] for k in MEASURED_KEYS if k in node}
    when = node.get("machine", {}).get("date_utc")
    out["node_measured"] = f"fullnode.json ({when}: its own load, GEMM rates and per-stage seconds)"
    return out


def main() -> dict:
    cfg = load_config(CONFIG)
    load_before = os.getloadavg()
    sgemm = gemm_rate(np.float32)
    dgemm = gemm_rate(np.float64)
    figs = plan_figures(cfg)
    f32 = figs["node_gflop"] - figs["node_gflop_float64"]
    deg = degraded_figures()
    sgemm_after = gemm_rate(np.float32)
    out = {
        "config": "data/configs/morfeo.yaml",
        "load_average_1_5_15min": list(load_before),
        "gemm_gflops": sgemm,
        "gemm_gflops_after": sgemm_after,
        "dgemm_gflops": dgemm,
        **figs,
        "node_wall_s_predicted": f32 / sgemm + figs["node_gflop_float64"] / dgemm,
        "node_wall_s_predicted_all_sgemm": figs["node_gflop"] / sgemm,
        "node_wall_s_target": 1800.0,
        "node_wall_s": None,  # not run here: measured_node() from fullnode.json, if any
        "before": BEFORE_GFLOP,
        "degraded_speedup": deg["one_pattern"]["1_missing"]["speedup"],
        "degraded_speedup_vs_projected_direct": deg["one_pattern"]["1_missing"][
            "speedup_vs_projected_direct"
        ],
        "degraded_speedup_two_missing": deg["one_pattern"]["2_missing"]["speedup"],
        "degraded": deg,
        "bench_peak_rss_mib": peak_rss_mib(),
    }
    out.update(measured_node())
    write_result("fullset", out)
    return out


if __name__ == "__main__":
    print(main())
