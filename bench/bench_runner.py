"""The closed HO loop of the runner on mini (``runner/loop.py``): frames per second.

The mini products are built by the pipeline into a temporary store (not timed); the
loop then runs 1000 frames at 500 Hz (POLC law, NGS tip-tilt loop on, science sampled
every other frame after settling, the open-loop reference every tenth) on a fresh
:class:`~morfeo_calib.runner.physical_model.PhysicalModel`. Figures: ``mini_steps_per_s``
(loop frames per second of wall time), ``mini_loop_s``, ``mini_model_init_s`` (the
physical model's construction) and ``mini_physical_step_per_s`` (``PhysicalModel.step``
alone, science included, for comparison).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import write_result

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "mini.yaml"
STEPS = 1000


def main() -> dict:
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import load_products, run_loop
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    cfg = load_config(CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(tmp)
        targets = ["command_matrix", "polc", "modal_bases", "temporal_filters"]
        items = plan(cfg, default_graph(), store, targets, elevation_nodes(cfg))
        run_plan(cfg, items, store, make_executor(workers=cfg.compute.n_workers))
        products = load_products(cfg, store, 90.0 - cfg.atmosphere.zenith_angle_deg)
    t0 = time.perf_counter()
    pm = PhysicalModel(cfg, seed=0, options=RunnerOptions(duration_s=STEPS / products.ho.rate_hz))
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = run_loop(pm, products, STEPS)
    loop_s = time.perf_counter() - t0
    n = 200
    c = np.zeros(pm.n_commands)
    t0 = time.perf_counter()
    for k in range(n):
        pm.step(k / products.ho.rate_hz, c)
    step_s = time.perf_counter() - t0
    figures = {
        "mini_steps_per_s": STEPS / loop_s,
        "mini_loop_s": loop_s,
        "mini_model_init_s": init_s,
        "mini_physical_step_per_s": n / step_s,
        "steps": STEPS,
        "diverged": result.diverged,
    }
    write_result("runner", figures)
    return figures


if __name__ == "__main__":  # pragma: no cover
    print(main())
