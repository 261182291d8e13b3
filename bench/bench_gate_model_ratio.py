"""The gate's deterministic model check across elevation (issue 18: a 10 % degradation).

``reference_model_residual_ratio`` is the expected tip-tilt-removed field residual of the
products' static reconstructor ``M2C·Mc`` under the runner's own statistics over that of
the runner's MMSE optimum in the same modes (:func:`~morfeo_calib.runner.gate.
reference_model_ratio`). It does not depend on the seed (no realisation enters it), so
the correct products' ratio is a curve of elevation alone; the check separates a correct
product from a degraded one at every elevation when the threshold ``T`` lies above the
curve's maximum and below 1.1 × its minimum.

This bench builds the mini HO chain at every 5° from 30° to 85° and writes, for the
gate's sampling (``validation.oversampling``) and for oversampling 1:

* ``ratio`` per elevation, the threshold, the correct products' ``relative_margin``
  (1 − ratio / T) and ``smallest_degradation_rejected`` (T / ratio − 1: a product whose
  model residual exceeds the correct one's by more than this fails);
* ``max_ratio``, ``min_ratio``, ``worst_margin`` and ``worst_degradation_rejected`` over
  the curve.

About 4 minutes on 2 cores (``python -m bench.run gate_model_ratio``).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import write_result
from morfeo_calib.config import load_config
from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.gate import GateThresholds, reference_model_ratio, runner_options
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.mmse_reference import runner_statistics
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "mini.yaml"
ELEVATIONS = tuple(float(e) for e in np.arange(30.0, 85.1, 5.0))
HO_STAGES = ("command_matrix", "polc", "temporal_filters")


def model_ratio_curve(cfg, store: Store, elevations, oversampling: int) -> list[dict]:
    """The correct products' model ratio at each elevation (products in ``store``)."""
    th = GateThresholds.from_config(cfg).max_reference_model_residual_ratio
    rows = []
    for e in elevations:
        products = load_products(cfg, store, e, ngs_loops=False)
        opt = runner_options(cfg, RunnerOptions(oversampling=oversampling))
        pm = PhysicalModel(cfg, zenith_angle_deg=zenith_from_elevation(e), seed=0, options=opt)
        m = reference_model_ratio(runner_statistics(pm), products)
        rows.append({
            "elevation_deg": e,
            "ratio": m["ratio"],
            "products_nm": m["products_nm"],
            "optimum_nm": m["optimum_nm"],
            "relative_margin": 1.0 - m["ratio"] / th,
            "smallest_degradation_rejected": th / m["ratio"] - 1.0,
        })  # fmt: skip
    return rows


def summary(rows: list[dict]) -> dict:
    r = [x["ratio"] for x in rows]
    return {
        "max_ratio": max(r),
        "min_ratio": min(r),
        "worst_margin": min(x["relative_margin"] for x in rows),
        "worst_degradation_rejected": max(x["smallest_degradation_rejected"] for x in rows),
    }


def main() -> dict:
    cfg = load_config(CONFIG)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gate_ratio_") as tmp:
        store = Store(Path(tmp) / "store")
        nodes: list[Mapping[str, Any]] = [{"elevation_deg": e} for e in ELEVATIONS]
        run_plan(cfg, plan(cfg, default_graph(), store, HO_STAGES, nodes), store,
                 make_executor(workers=2))  # fmt: skip
        build_s = time.perf_counter() - t0
        curves = {}
        for ov in sorted({int(cfg.validation.oversampling), 1}):
            rows = model_ratio_curve(cfg, store, ELEVATIONS, ov)
            curves[f"oversampling_{ov}"] = {"elevations": rows, **summary(rows)}
    th = GateThresholds.from_config(cfg).max_reference_model_residual_ratio
    out = {
        "config": "mini",
        "threshold": th,
        "gate_oversampling": int(cfg.validation.oversampling),
        "build_s": build_s,
        "wall_s": time.perf_counter() - t0,
        **curves,
    }
    write_result("gate_model_ratio", out)
    return out


if __name__ == "__main__":  # pragma: no cover
    print(main())
