"""Schedule figures: nodes per night for three declinations, the build time of an HO node
(mini) and of a PFDM-angle-only node, and the rebuild time of the LO products (the
reconstructor and its 7 multirate patterns) for a new field rotation, by the stages and by
the former per-pattern path in the same run.

Written to ``bench/results/schedule.json``. Times are wall-clock on this machine (shared
cores: compare only figures of the same run).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from bench.common import timer, write_result

ROOT = Path(__file__).resolve().parents[1]
NIGHT = "2026-12-17"
RA_DEG = 75.0  # transits near local midnight in mid-December
DECS = (-60.0, -30.0, 10.0)


def _shortest(p, loop: str) -> float | None:
    """Shortest time a node of ``loop`` is in use, over the segments not cut by the start
    or end of an observed span."""
    edges = {t for span in p.spans_s for t in span}
    full = [
        s.end_s - s.start_s
        for s in p.segments
        if s.loop == loop and s.start_s not in edges and s.end_s not in edges
    ]
    return min(full, default=None)


def nodes_per_night(config: Path) -> dict:
    from morfeo_calib.config import load_config
    from morfeo_calib.schedule.geometry import Target
    from morfeo_calib.schedule.timeline import LOOPS, night_plan

    cfg = load_config(config)
    out = {}
    for dec in DECS:
        with timer() as t:
            p = night_plan(cfg, Target.from_degrees(RA_DEG, dec), NIGHT)
        observed = sum(b - a for a, b in p.spans_s)
        out[f"dec_{dec:+.0f}"] = {
            "observed_h": observed / 3600.0,
            "distinct_nodes": {loop: len(p.nodes(loop)) for loop in LOOPS},
            "switches": {loop: sum(s.loop == loop for s in p.segments) for loop in LOOPS},
            "shortest_interval_s": {loop: _shortest(p, loop) for loop in LOOPS},
            "plan_seconds": t["s"],
        }
    out["grids"] = {k: v for k, v in vars(p.grids).items() if not k.startswith("_")}
    return out


def ho_node_build(config: Path) -> dict:
    """Build time of one HO node (Mc, POLC and the degraded matrices, with everything
    node-dependent) once the node-independent products exist, and of a node that differs
    only by its PFDM angle."""
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.schedule.products import node_items
    from morfeo_calib.schedule.timeline import node_conditions, node_grids

    cfg = load_config(config)
    graph = default_graph()
    grids = node_grids(cfg)
    ex = make_executor(workers=cfg.compute.n_workers)
    out = {}
    try:
        with tempfile.TemporaryDirectory() as d:
            store = Store(d)
            first = node_conditions(cfg, grids, "ho", 20)
            with timer() as t0:
                run_plan(cfg, node_items(cfg, graph, store, "ho", first), store, ex)
            second = node_conditions(cfg, grids, "ho", 21)
            items = node_items(cfg, graph, store, "ho", second)
            with timer() as t1:
                rep = run_plan(cfg, items, store, ex)
            pf_only = {**second, "pfdm_rotation_deg": second["pfdm_rotation_deg"] + 0.1}
            items_pf = node_items(cfg, graph, store, "ho", pf_only)
            with timer() as t2:
                rep_pf = run_plan(cfg, items_pf, store, ex)
            out = {
                "first_node_with_shared_products_s": t0["s"],
                "ho_node_s": t1["s"],
                "ho_node_products_built": len(rep.computed),
                "pfdm_angle_only_node_s": t2["s"],
                "pfdm_angle_only_products_built": len(rep_pf.computed),
                "pfdm_angle_only_stages": sorted(
                    {it.stage.name for it in items_pf if it.key in set(rep_pf.computed)}
                ),
            }
    finally:
        ex.close()
    return out


def _direct_lo_pattern(cfg, rho: float, validity: tuple[bool, ...]) -> None:
    """The former per-pattern path (before the node geometry memo): the NGS frame, the
    LO interaction, the weights and the tip-tilt variances recomputed for every pattern."""
    import numpy as np

    from morfeo_calib.multirate.lut import fast_pattern
    from morfeo_calib.schedule.conditions import ngs_frame
    from morfeo_calib.tomography.low_order import lo_dc_weights, lo_reconstructor, lo_sensors
    from morfeo_calib.tomography.ngs_stage import conditioning

    turned = ngs_frame(cfg, {"field_rotation_deg": rho})
    sensors = lo_sensors(turned)
    eff = fast_pattern(validity, [w.frame_rate_hz for w in sensors])
    r, observed = lo_reconstructor(turned, eff)
    np.asarray(observed, dtype=np.int64)
    lo_dc_weights(turned, validity)
    conditioning(r, observed)


def lo_node_rebuild(config: Path, repeats: int = 5) -> dict:
    """Compute time of the LO products of a new field-rotation node (through the stages'
    compute on their restricted config views, no store), each repeat at a field rotation
    not seen before (the node geometry memo misses once per node):

    * ``patterns_*``: the 7 multirate patterns of the LO loop (the acceptance figure,
      target ``target_patterns_s``);
    * ``node_*``: the 7 patterns and the ``lo_reconstructor`` (which adds the LO → DM
      combiner, memoised per DM geometry);
    * ``direct_patterns_*``: the same 7 patterns by the former path, in the same run
      (:func:`_direct_lo_pattern`), for the speed-up.
    """
    from morfeo_calib.config import load_config
    from morfeo_calib.multirate import stage as multirate_stage
    from morfeo_calib.pipeline.stage import StageContext
    from morfeo_calib.pipeline.view import restricted
    from morfeo_calib.tomography.low_order import lo_sensors
    from morfeo_calib.tomography.ngs_stage import LO_STAGE

    cfg = load_config(config)
    lut = multirate_stage.STAGE
    lut_view = restricted(cfg, lut.reads, lut.name)
    lo_view = restricted(cfg, LO_STAGE.reads, LO_STAGE.name)
    variants = [v for v in multirate_stage._variants(cfg) if v["loop"] == "lo"]
    n_sensors = len(lo_sensors(cfg))

    serial = lambda fn, xs: [fn(x) for x in xs]  # noqa: E731

    def patterns(rho: float) -> None:
        for v in variants:
            lut.compute(StageContext(lut_view, {"field_rotation_deg": rho, **v}, {}, serial))

    def node(rho: float) -> None:
        patterns(rho)
        LO_STAGE.compute(StageContext(lo_view, {"field_rotation_deg": rho}, {}, serial))

    def direct(rho: float) -> None:
        for v in variants:
            _direct_lo_pattern(cfg, rho, tuple(v["validity"]))

    out = {"patterns": len(variants), "lo_sensors": n_sensors, "target_patterns_s": 0.05}
    out["load_average_1min_before"] = os.getloadavg()[0]
    for k, (name, fn) in enumerate(
        (("direct_patterns", direct), ("patterns", patterns), ("node", node))
    ):
        fn(0.0)  # warm caches (valid-subaperture maps, the combiner, imports)
        times = []
        for i in range(repeats):
            t = time.perf_counter()
            fn(1.145 * (i + 1) + 0.01 * k)  # a new field rotation each time
            times.append(time.perf_counter() - t)
        out[f"{name}_seconds_min"] = min(times)
        out[f"{name}_seconds_median"] = sorted(times)[len(times) // 2]
        out[f"{name}_seconds_max"] = max(times)
    out["load_average_1min_after"] = os.getloadavg()[0]
    out["speedup_patterns_median"] = (
        out["direct_patterns_seconds_median"] / out["patterns_seconds_median"]
    )
    return out


def main() -> dict:
    mini = ROOT / "data" / "configs" / "mini.yaml"
    morfeo = ROOT / "data" / "configs" / "morfeo.yaml"
    figures = {
        "night": NIGHT,
        "ra_deg": RA_DEG,
        "nodes_per_night_morfeo": nodes_per_night(morfeo),
        "nodes_per_night_mini": nodes_per_night(mini),
        "ho_node_build_mini": ho_node_build(mini),
        "lo_node_rebuild_morfeo": lo_node_rebuild(morfeo),
        "lo_node_rebuild_mini": lo_node_rebuild(mini),
    }
    write_result("schedule", figures)
    return figures


def main_lo() -> dict:
    """Re-measure the LO node rebuild only, keeping the other figures of the last full
    run in ``bench/results/schedule.json`` (each section says when it was measured)."""
    from bench.common import RESULTS, machine

    path = RESULTS / "schedule.json"
    doc = json.loads(path.read_text())
    figures = {k: v for k, v in doc.items() if k not in ("benchmark", "machine")}
    figures.setdefault("sections_measured", {"full_run": doc["machine"]["date_utc"]})
    for name in ("morfeo", "mini"):
        figures[f"lo_node_rebuild_{name}"] = lo_node_rebuild(
            ROOT / "data" / "configs" / f"{name}.yaml"
        )
    figures["sections_measured"]["lo_node_rebuild"] = machine()["date_utc"]
    write_result("schedule", figures)
    return figures


if __name__ == "__main__":
    print(main_lo() if sys.argv[1:] == ["--lo"] else main())
