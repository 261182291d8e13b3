"""Stage ``multirate_lut``: one NGS-loop reconstructor per sensor-validity pattern (seed
Sec. "Multi-rate Control and Partial Reconstruction").

A fan-out, one product per (loop, validity pattern), catalogued by the conditions
``loop`` (``lo`` | ``ref``) and ``validity`` (one bool per sensor of that loop, config
order): the matrix the RTC applies when exactly those sensors delivered a frame. The 10×
rule is applied: a sensor slower than the fastest valid one by more than 10× is dropped
from the fast modes (``effective_validity``, :func:`~morfeo_calib.multirate.lut.fast_pattern`).
Rows of modes the pattern cannot observe are exactly zero. The reconstructors themselves
are those of the LO and Ref stages (:mod:`morfeo_calib.tomography.ngs_stage`).
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.multirate.lut import all_patterns, fast_pattern
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import LOOP_CHECKS, DatasetSpec, GateCoverage, ProductType
from morfeo_calib.schedule.conditions import field_rotation_deg, ngs_frame
from morfeo_calib.schedule.ngs_cache import lo_node_geometry
from morfeo_calib.tomography.low_order import lo_sensors
from morfeo_calib.tomography.ngs_stage import (
    NGS_READS,
    conditioning,
    layer_m2c,
    layer_variances,
    lo_estimate,
    ref_estimate,
)
from morfeo_calib.tomography.truth import ref_reconstructor, ref_sensors


def _variants(cfg) -> list[dict]:
    out = []
    for loop, sensors in (("lo", lo_sensors(cfg)), ("ref", ref_sensors(cfg))):
        out += [{"loop": loop, "validity": list(p)} for p in all_patterns(len(sensors))]
    return out


def _lut(ctx: StageContext) -> StageResult:
    loop = ctx.conditions["loop"]
    validity = tuple(bool(v) for v in ctx.conditions["validity"])
    # sensor names, order and frame rates do not turn with the field
    sensors = lo_sensors(ctx.cfg) if loop == "lo" else ref_sensors(ctx.cfg)
    eff = fast_pattern(validity, [w.frame_rate_hz for w in sensors])
    if loop == "lo":
        # the node's LO geometry (D, weights), shared by its 7 patterns and the
        # lo_reconstructor (memoised): only the reduced solve is per pattern
        g = lo_node_geometry(ctx.cfg, field_rotation_deg(ctx.conditions))
        r, observed = g.reconstructor(eff)
    else:
        cfg = ngs_frame(ctx.cfg, ctx.conditions)
        r, observed = ref_reconstructor(
            cfg, eff, layer_m2c=layer_m2c(ctx), layer_variances=layer_variances(ctx)
        )
    out = {
        "R": Dataset(r, "1/rad" if loop == "lo" else "m/rad", ("mode", "slope")),
        "observed": Dataset(np.asarray(observed, dtype=np.int64), "1", ("mode",)),
        "effective_validity": Dataset(np.asarray(eff), "1", ("sensor",)),
    }
    if loop == "lo":
        out["dc_weights"] = Dataset(g.dc_weights(validity), "1", ("sensor",))
    return StageResult(
        out, {"wfs": [w.name for w in sensors], "diagnostics": conditioning(r, observed)}
    )


MULTIRATE_LUT = ProductType(
    "multirate_lut",
    1,
    "Look-up tables indexed by sensor-validity pattern and integration-time tables.",
    required_conditions=("loop", "validity"),
    datasets=(
        DatasetSpec(
            "R", ("1/rad", "m/rad"), ("mode", "slope"), "reconstructor (LO: 1/rad, Ref: m/rad)"
        ),
        DatasetSpec("observed", "1", ("mode",), "indices of the modes this pattern observes"),
        DatasetSpec("effective_validity", "1", ("sensor",), "pattern after the 10x rule"),
        DatasetSpec("dc_weights", "1", ("sensor",), "tip-tilt DC weights (LO only)", False),
    ),
)


def _estimate(cfg, conditions) -> Estimate:
    """The reconstructor of this pattern's valid sensors (after the 10× rule)."""
    validity = tuple(bool(v) for v in conditions["validity"])
    if conditions["loop"] == "lo":
        eff = fast_pattern(validity, [w.frame_rate_hz for w in lo_sensors(cfg)])
        return lo_estimate(cfg, list(eff))
    eff = fast_pattern(validity, [w.frame_rate_hz for w in ref_sensors(cfg)])
    return ref_estimate(cfg, list(eff))


STAGE = Stage(
    "multirate_lut",
    MULTIRATE_LUT,
    _lut,
    # compute.dtype: the Ref interaction blocks are cast to it (interaction_block);
    # zenith angle: the Ref slope-noise weights (r0 along the line of sight)
    reads=NGS_READS + ("reconstruction", "compute.dtype", "atmosphere.zenith_angle_deg"),
    inputs=("modal_bases",),
    conditions=("loop", "validity", "field_rotation_deg"),
    variants=_variants,
    variant_estimate=_estimate,
    # 2: the Ref patterns keep or drop degenerate KL clusters whole (the LO ones unchanged)
    # 3: NGS slope noise of the windowed CoG (ngs_centroiding)
    version=3,
    description="One LO / Ref reconstructor per sensor-validity pattern.",
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("lo_lut_*", "ref_lut_*", "ref_step_gain_error", *LOOP_CHECKS),
        reason="the matrix the RTC applies for each validity pattern (the all-valid one "
        "included): each entry against the runner's own NGS interaction, and the patterns "
        "the loop meets applied in closed loop",
    ),
)
