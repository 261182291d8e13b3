"""A night of HO nodes on N dask workers: measured on mini, extrapolated to full scale.

Measured (same run, same machine, dask worker processes as ``build --cluster local``
starts them: one BLAS thread each):

* the wall time of ``K`` mini HO nodes (command, POLC and degraded command matrices with
  everything node-dependent; the node-independent products built first, not timed) on
  1 worker and on 2 workers, and so the per-node time and the 2-worker efficiency;
* the float32 GEMM rate of one worker alone and of each of two workers running at once.

Extrapolated (a *plan* extrapolation, not a measurement): a full-scale MORFEO node's time
on one worker is the plan's FLOP figure of its node-dependent products
(``build --dry-run`` estimates, data/configs/morfeo.yaml) over the worker's GEMM rate —
the full-scale HO chain runs at GEMM speed (``bench/results/hochain.json``:
``ratio_to_gemm``), the mini one far below it (small matrices, Python overhead). A night's
wall time on N workers is ``ceil(nodes / N)`` node times (nodes are independent tasks;
workers on separate hardware), with the nodes of a night from
``bench/results/schedule.json`` (distinct HO nodes per declination). Keeping up with the
seed's HO update every 4 minutes needs ``ceil(t_node / 240 s)`` workers building nodes
ahead (and ``ceil(t_node / shortest interval)`` for the schedule's shortest one).

Written to ``bench/results/night.json``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path

from bench.common import RESULTS, write_result

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "data" / "configs" / "mini.yaml"
MORFEO = ROOT / "data" / "configs" / "morfeo.yaml"
#: Mini HO nodes timed per worker count (consecutive nodes of the HO grid).
K_NODES = 2
#: The seed's HO update interval [s] (about 4 minutes at 60° zenith).
SEED_HO_UPDATE_S = 240.0
GEMM_N = 4096
WORKERS = (1, 2, 4, 8, 16, 32, 64)


def gemm_gflops(n: int = GEMM_N, repeats: int = 3) -> float:
    """Best float32 GEMM rate [GFLOP/s] of this process (runs in a worker)."""
    import numpy as np

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b  # warm
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2.0 * n**3 / best / 1e9


def _node_flops(cfg, nodes) -> tuple[float, float]:
    """Plan FLOPs of the node-dependent products of one HO node and of the products
    shared by every node (built once)."""
    from morfeo_calib.pipeline.build import _NoStore
    from morfeo_calib.pipeline.cluster import NodeSpec, node_plan
    from morfeo_calib.pipeline.registry import default_graph

    graph = default_graph()
    a, b = (node_plan(cfg, graph, _NoStore(), NodeSpec(loop="ho"), n) for n in nodes[:2])
    shared = {it.key for it in a} & {it.key for it in b}
    node = sum(it.estimate.flops for it in a if it.key not in shared)
    return node, sum(it.estimate.flops for it in a if it.key in shared)


def _ho_nodes(cfg, k: int) -> list[dict]:
    from morfeo_calib.schedule.timeline import node_conditions, node_grids

    grids = node_grids(cfg)
    return [node_conditions(cfg, grids, "ho", 20 + i) for i in range(k)]


def measure_mini(n_workers: int) -> dict:
    """K mini HO nodes on ``n_workers`` local worker processes (shared products first)."""
    from distributed import Client, wait

    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.cluster import NodeSpec, run_tasks, split_tasks
    from morfeo_calib.pipeline.clusters import local_cluster
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    cfg = load_config(MINI)
    nodes = _ho_nodes(cfg, K_NODES)
    spec = NodeSpec(loop="ho")
    with (
        tempfile.TemporaryDirectory() as d,
        local_cluster(cfg, n_workers, None) as cluster,
        Client(cluster) as client,
    ):
        client.wait_for_workers(n_workers)
        store = Store(d)
        tasks = split_tasks(cfg, default_graph(), store, spec, nodes)
        shared = [t for t in tasks if t.keys is not None]
        run_tasks(client, cfg, store, shared)
        # each worker's GEMM rate, all workers at once
        futs = [
            client.submit(gemm_gflops, pure=False, workers=[w], key=f"gemm-{w}")
            for w in client.scheduler_info()["workers"]
        ]
        wait(futs)
        gemm = [f.result() for f in futs]
        node_tasks = split_tasks(cfg, default_graph(), store, spec, nodes)
        t = time.perf_counter()
        report = run_tasks(client, cfg, store, node_tasks)
        wall = time.perf_counter() - t
        node_flops = sum(t.flops for t in node_tasks)
    return {
        "workers": n_workers,
        "nodes": K_NODES,
        "wall_s": wall,
        "products_built": len(report.computed),
        "workers_used": len({r["worker"] for r in report.results.values()}),
        "plan_gflop": node_flops / 1e9,
        "gemm_gflops_per_worker": gemm,
    }


def main() -> dict:
    from morfeo_calib.config import load_config

    load_start = os.getloadavg()
    one, two = measure_mini(1), measure_mini(2)
    load_end = os.getloadavg()
    t_node_mini = one["wall_s"] / one["nodes"]
    efficiency = one["wall_s"] / (2.0 * two["wall_s"])
    gemm_alone = one["gemm_gflops_per_worker"][0]
    gemm_shared = min(two["gemm_gflops_per_worker"])

    cfg = load_config(MORFEO)
    node_flops, shared_flops = _node_flops(cfg, _ho_nodes(cfg, 2))
    t_node_full = node_flops / (gemm_alone * 1e9)
    t_shared_full = shared_flops / (gemm_alone * 1e9)

    # the whole machine's GEMM rate of the full-scale HO chain bench (an earlier run, its
    # BLAS on every core): the same extrapolation for one worker = this whole machine
    hochain = json.loads((RESULTS / "hochain.json").read_text())
    ref = {
        "gemm_gflops": hochain["gemm_gflops"],
        "gemm_n": hochain["gemm_n"],
        "date_utc": hochain["machine"]["date_utc"],
        "hochain_ratio_to_gemm": hochain["ratio_to_gemm"],
    }
    t_node_machine = node_flops / (ref["gemm_gflops"] * 1e9)
    ref["full_node_s_whole_machine_plan_extrapolation"] = t_node_machine
    ref["machines_to_keep_up_with_seed_4min"] = math.ceil(t_node_machine / SEED_HO_UPDATE_S)

    sched = json.loads((RESULTS / "schedule.json").read_text())["nodes_per_night_morfeo"]
    nights = {}
    for dec, doc in sched.items():
        if not dec.startswith("dec_"):
            continue
        n = doc["distinct_nodes"]["ho"]
        shortest = doc["shortest_interval_s"]["ho"]
        nights[dec] = {
            "ho_nodes": n,
            "observed_h": doc["observed_h"],
            "shortest_ho_interval_s": shortest,
            "night_wall_h_on_n_workers": {
                str(w): math.ceil(n / w) * t_node_full / 3600.0 for w in WORKERS
            },
            "night_wall_h_on_n_workers_at_measured_efficiency": {
                str(w): n * t_node_full / (w * (efficiency if w > 1 else 1.0)) / 3600.0
                for w in WORKERS
            },
            "workers_to_keep_up_with_shortest_interval": math.ceil(t_node_full / shortest),
            "night_wall_h_on_n_whole_machines_hochain_gemm": {
                str(w): math.ceil(n / w) * t_node_machine / 3600.0 for w in WORKERS
            },
            "machines_to_keep_up_with_shortest_interval": math.ceil(t_node_machine / shortest),
        }
    figures = {
        "mini_1_worker": one,
        "mini_2_workers": two,
        "mini_node_s_1_worker": t_node_mini,
        "mini_node_s_2_workers_throughput": two["wall_s"] / two["nodes"],
        "mini_speedup_2_workers": one["wall_s"] / two["wall_s"],
        "mini_efficiency_2_workers": efficiency,
        "mini_achieved_gflops_1_worker": one["plan_gflop"] / one["wall_s"],
        "gemm_gflops_worker_alone": gemm_alone,
        "gemm_gflops_per_worker_two_at_once": gemm_shared,
        "gemm_n": GEMM_N,
        "full_node_plan_gflop": node_flops / 1e9,
        "full_shared_plan_gflop": shared_flops / 1e9,
        "full_node_s_one_worker_plan_extrapolation": t_node_full,
        "full_shared_s_one_worker_plan_extrapolation": t_shared_full,
        "seed_ho_update_s": SEED_HO_UPDATE_S,
        "workers_to_keep_up_with_seed_4min": math.ceil(t_node_full / SEED_HO_UPDATE_S),
        "reference_whole_machine": ref,
        "load_average_1min_start_end": [load_start[0], load_end[0]],
        "nights": nights,
        "note": (
            "full-scale figures are a plan extrapolation: the plan's FLOP estimate of a "
            "node's products over the float32 GEMM rate of one dask worker process (one "
            "BLAS thread) of this machine, measured in this run (and, in "
            "reference_whole_machine, over the whole machine's GEMM rate of hochain.json); "
            "mini figures are measured; the machine is shared (load_average_1min_start_end): "
            "compare only figures of one run"
        ),
    }
    write_result("night", figures)
    return figures


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
