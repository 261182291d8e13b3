"""The closed HO loop of the runner on mini (``runner/loop.py``): frames per second.

The mini products are built by the pipeline into a temporary store (not timed); the
loop then runs 1000 frames at 500 Hz (POLC law, NGS tip-tilt loop on, science sampled
every other frame after settling, the open-loop reference every tenth) on a fresh
:class:`~morfeo_calib.runner.physical_model.PhysicalModel`. Figures: ``mini_steps_per_s``
(loop frames per second of wall time), ``mini_loop_s``, ``mini_model_init_s`` (the
physical model's construction) and ``mini_physical_step_per_s`` (``PhysicalModel.step``
alone, science included, for comparison).

Full MORFEO scale (``data/configs/morfeo.yaml``: 6 LGS WFS 68 × 68, 3 DMs of 6849
actuators, 35 layers), each part in a fresh interpreter (:func:`bench.common.run_isolated`,
for a clean peak RSS):

* **measured** — ``full_steps_per_s``: the full :class:`PhysicalModel` at
  ``oversampling = 1`` (runner pixel = the configuration's pupil pixel, 8 cm; the largest
  that fits 24 GB) stepped with random commands, plus the products' mat-vec (float32,
  n_dm_modes × n_lgs_slopes = 6265 × 38 640, random) that a loop frame adds;
  ``full_model_init_s`` and ``full_peak_rss_mib`` with it;
* **estimated** — ``full_os2_steps_per_s_estimated``, the default ``oversampling = 2``,
  not attempted on 24 GB (its per-sample operators grow 4× from the oversampling-1
  model's ~12 GB peak): the runner on the MORFEO geometry scaled by
  ``FULL_SCALE`` = 0.5 in linear size (subaperture size, pixel, pitches and all 35
  layers kept), its step minus the DM → slopes mat-vec scaled by 1/k², plus the
  full-size DM → slopes (float64, 38 940 × 6849, random) and products' mat-vecs.
"""

from __future__ import annotations

import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, run_isolated, write_result

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "mini.yaml"
FULL_CONFIG = CONFIG.parent / "morfeo.yaml"
STEPS = 1000
FULL_SCALE = 0.5
FULL_STEPS = 5
FULL_MATVECS = 5


def _timed(fn, n: int) -> float:
    """Mean wall time [s] of ``fn()`` over ``n`` calls (after one warm-up call)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def scaled_config(k: float):
    """The MORFEO configuration scaled by ``k`` in linear size (module docstring)."""
    import yaml

    from morfeo_calib.config import parse_config

    d = yaml.safe_load(FULL_CONFIG.read_text())
    t = d["telescope"]
    t["diameter_m"] *= k
    t["pupil_samples"] = int(round(t["pupil_samples"] * k))
    for w in d["wfs"]:
        if w["n_subap"] > 2:
            w["n_subap"] = int(round(w["n_subap"] * k))
    for x in d["dms"] + d["reconstruction"]:
        x["n_modes"] = int(x["n_modes"] * k * k * 0.95)
    return parse_config(yaml.safe_dump(d, sort_keys=False), f"morfeo-scaled-{k:g}.yaml")


def full_scale_measured() -> dict:
    """The full model at oversampling 1 (module docstring); run in a fresh interpreter."""
    from morfeo_calib.config import derived, load_config
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    cfg = load_config(FULL_CONFIG)
    rate = float(next(w for w in cfg.wfs if w.kind == "lgs").frame_rate_hz)
    n_lgs = sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs")
    n_modes = sum(d.n_modes for d in cfg.dms)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    opt = RunnerOptions(oversampling=1, duration_s=(FULL_STEPS + 2) / rate)
    pm = PhysicalModel(cfg, seed=0, options=opt)
    init_s = time.perf_counter() - t0
    c = rng.standard_normal(pm.n_commands) * 1e-8
    frame = iter(range(FULL_STEPS + 1))
    step_s = _timed(lambda: pm.step(next(frame) / rate, c), FULL_STEPS)
    peak = peak_rss_mib()
    pm = None  # free the model before the products' matrix
    mc = rng.random((n_modes, n_lgs), dtype=np.float32)
    s32 = rng.standard_normal(n_lgs).astype(np.float32)
    mvm_s = _timed(partial(np.matmul, mc, s32), FULL_MATVECS)
    return {
        "full_steps_per_s": 1.0 / (step_s + mvm_s),
        "full_estimated": False,
        "full_oversampling": 1,
        "full_model_init_s": init_s,
        "full_step_s": step_s,
        "full_peak_rss_mib": peak,
    }


def full_scale() -> dict:
    """Full-scale estimate at oversampling 2 (module docstring); a fresh interpreter."""
    from morfeo_calib.config import derived, load_config
    from morfeo_calib.runner.phase_screens import screen_pixel_m
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
    from morfeo_calib.runner.sh_model import subaperture_sampling

    cfg = load_config(FULL_CONFIG)
    n_slopes = sum(derived.n_slopes(cfg, w) for w in cfg.wfs)
    n_lgs = sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs")
    n_act = {d.name: len(derived.dm_actuator_positions(cfg, d)) for d in cfg.dms}
    n_modes = sum(d.n_modes for d in cfg.dms)
    lgs0 = next(w for w in cfg.wfs if w.kind == "lgs")
    n_samples = subaperture_sampling(cfg, lgs0, screen_pixel_m(cfg, 2), "lenslet").x.size
    rng = np.random.default_rng(0)

    d_full = rng.random((n_slopes, sum(n_act.values())))  # float64, as the runner's
    c_full = rng.standard_normal(d_full.shape[1])
    dm_full_s = _timed(partial(np.matmul, d_full, c_full), FULL_MATVECS)
    del d_full
    mc = rng.random((n_modes, n_lgs), dtype=np.float32)
    s32 = rng.standard_normal(n_lgs).astype(np.float32)
    mvm_s = _timed(partial(np.matmul, mc, s32), FULL_MATVECS)
    del mc
    dense_peak = peak_rss_mib()

    k = FULL_SCALE
    small = scaled_config(k)
    rate = float(lgs0.frame_rate_hz)
    t0 = time.perf_counter()
    pm = PhysicalModel(small, seed=0, options=RunnerOptions(duration_s=(FULL_STEPS + 2) / rate))
    init_s = time.perf_counter() - t0
    c = rng.standard_normal(pm.n_commands) * 1e-8
    frame = iter(range(FULL_STEPS + 1))
    step_s = _timed(lambda: pm.step(next(frame) / rate, c), FULL_STEPS)
    dm_small_s = _timed(lambda: pm.dm_to_slopes @ c, FULL_MATVECS)
    rest_s = max(step_s - dm_small_s, 0.0)
    full_step_s = rest_s / k**2 + dm_full_s + mvm_s
    return {
        "full_os2_steps_per_s_estimated": 1.0 / full_step_s,
        "full_os2_method": (
            f"runner on MORFEO scaled x{k:g} in linear size (35 layers), step minus its "
            "DM->slopes mat-vec scaled by 1/k^2, plus the full-size DM->slopes (float64) "
            "and products' (float32) mat-vecs measured on random matrices of the true shape"
        ),
        "full_os2_not_built_reason": (
            "not attempted: the per-sample operators (layers -> slopes, screens) grow 4x "
            "from the oversampling-1 model, which already peaks at full_peak_rss_mib"
        ),
        "full_n_slopes": n_slopes,
        "full_n_lgs_slopes": n_lgs,
        "full_n_actuators": n_act,
        "full_n_dm_modes": n_modes,
        "full_n_layers": len(cfg.atmosphere.heights_m),
        "full_lgs_wfs_samples": n_samples,
        "full_dm_to_slopes_matvec_s": dm_full_s,
        "full_mvm_s": mvm_s,
        "full_mvm_shape": [n_modes, n_lgs],
        "full_dense_peak_rss_mib": dense_peak,
        "scaled_linear_factor": k,
        "scaled_n_slopes": pm.n_slopes,
        "scaled_n_actuators": pm.n_commands,
        "scaled_model_init_s": init_s,
        "scaled_step_s": step_s,
        "scaled_dm_to_slopes_matvec_s": dm_small_s,
        "scaled_peak_rss_mib": peak_rss_mib(),
    }


def main() -> dict:
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import GATE_STAGES, load_products, run_loop
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    cfg = load_config(CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(tmp)
        items = plan(cfg, default_graph(), store, GATE_STAGES, elevation_nodes(cfg))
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
    figures.update(gate_timing())
    for fn in ("full_scale_measured", "full_scale"):
        code = f"import json; from bench.bench_runner import {fn}; print(json.dumps({fn}()))"
        figures.update(run_isolated(code))
    write_result("runner", figures)
    return figures


def gate_timing(seeds=(0,), elevations=None) -> dict:
    """Wall time of the mini gate (``validate``: algebraic checks, then the closed loop
    with every product loop, ``validation.steps`` frames) on products the pipeline builds
    at each elevation, and every check's relative margin (``gate_margins``)."""
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.gate import validate
    from morfeo_calib.runner.loop import GATE_STAGES

    cfg = load_config(CONFIG)
    elevations = elevations or (90.0 - cfg.atmosphere.zenith_angle_deg,)
    out: dict = {"gate_runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(tmp)
        nodes = [{"elevation_deg": float(e)} for e in elevations]
        run_plan(cfg, plan(cfg, default_graph(), store, GATE_STAGES, nodes),
                 store, make_executor(workers=cfg.compute.n_workers))  # fmt: skip
        for e in elevations:
            for seed in seeds:
                t0 = time.perf_counter()
                r = validate(cfg, store, float(e), seed=seed)
                dt = time.perf_counter() - t0
                out["gate_runs"].append({
                    "elevation_deg": float(e), "seed": int(seed), "passed": r.passed,
                    "gate_s": dt,
                    "margins": {c.name: c.relative_margin for c in r.checks},
                })  # fmt: skip
    out["gate_s"] = out["gate_runs"][0]["gate_s"]
    return out


def record_gate(seeds=(0,), elevations=None) -> dict:
    """:func:`gate_timing` merged into an existing ``runner.json`` (``make bench`` writes
    the whole file; this updates the gate's figures alone)."""
    import json

    from bench.common import RESULTS

    path = RESULTS / "runner.json"
    doc = json.loads(path.read_text()) if path.is_file() else {}
    doc = {k: v for k, v in doc.items() if k not in ("benchmark", "machine")}
    doc.update(gate_timing(seeds, elevations))
    write_result("runner", doc)
    return doc


if __name__ == "__main__":  # pragma: no cover
    import sys

    if sys.argv[1:2] == ["gate"]:
        print(record_gate())
    else:
        print(main())
