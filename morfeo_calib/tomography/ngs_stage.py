"""Stages of the NGS loops: ``lo_reconstructor`` and ``ref_reconstructor`` (listed by
:mod:`morfeo_calib.tomography.stage`; their per-validity-pattern look-up tables are the
``multirate_lut`` stage of :mod:`morfeo_calib.multirate.stage`).

* ``lo_reconstructor``: ``R[lo_mode, slope]`` over the LO WFS slopes (config order) for
  all sensors valid, the LO interaction ``D[slope, lo_mode]``, the combiner
  ``combiner/<DM>`` [m of command per unit of LO mode] (tip-tilt and focus on M4, plate
  scale as M4/DM1 counter-compensated quadratics) and the tip-tilt DC weights.
* ``ref_reconstructor``: ``R[layer_mode, slope]`` over the Ref WFS slopes, ~50 modes per
  layer (those the three Ref WFS can separate), all sensors valid.
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.modes.stage import DM_GEOMETRY_READS, bases_from_product
from morfeo_calib.pipeline.cost_models import ACTUATORS_PER_SAMPLE, least_squares, plane_fit
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import LOOP_CHECKS, DatasetSpec, GateCoverage, ProductType
from morfeo_calib.schedule.conditions import field_rotation_deg, ngs_frame
from morfeo_calib.schedule.ngs_cache import lo_combiner, lo_node_geometry
from morfeo_calib.tomography.low_order import LO_MODES, lo_sensors
from morfeo_calib.tomography.truth import (
    ref_interaction,
    ref_mode_counts,
    ref_reconstructor,
    ref_sensors,
)


def conditioning(r: np.ndarray, observed) -> dict:
    """Singular-value diagnostics of a reconstructor restricted to its observed modes."""
    rows = np.asarray(list(observed), dtype=int)
    if rows.size == 0:
        return {"condition_number": None, "sigma_max": 0.0, "sigma_min": 0.0}
    sv = np.linalg.svd(r[rows], compute_uv=False)
    return {
        "condition_number": float(sv[0] / sv[-1]),
        "sigma_max": float(sv[0]),
        "sigma_min": float(sv[-1]),
    }


#: The NGS chain uses the ideal DMs (their geometry, not their mis-registration).
NGS_READS = (
    "telescope",
    "ngs",
    "wfs",
    "ngs_centroiding",
    *DM_GEOMETRY_READS,
    "atmosphere.seeing_arcsec",
    "atmosphere.r0_m",
    "atmosphere.reference_wavelength_nm",
    "atmosphere.outer_scale_m",
)


def _lo(ctx: StageContext) -> StageResult:
    # the node's LO geometry, shared with its multirate patterns (memoised)
    g = lo_node_geometry(ctx.cfg, field_rotation_deg(ctx.conditions))
    r, observed = g.reconstructor()
    sensors = lo_sensors(ctx.cfg)  # names and order do not turn with the field
    out = {
        "R": Dataset(r, "1/rad", ("lo_mode", "slope")),
        "D": Dataset(np.array(g.d), "rad", ("slope", "lo_mode")),
        "observed": Dataset(np.asarray(observed, dtype=np.int64), "1", ("mode",)),
        "dc_weights": Dataset(g.dc_weights((True,) * len(sensors)), "1", ("sensor",)),
    }
    for dm, c in lo_combiner(ctx.cfg).items():  # DM geometry only (memoised)
        out[f"combiner/{dm}"] = Dataset(c, "m", ("actuator", "lo_mode"))
    return StageResult(
        out,
        {
            "modes": list(LO_MODES),
            "wfs": [w.name for w in sensors],
            "diagnostics": conditioning(r, observed),
        },
    )


def layer_m2c(ctx: StageContext) -> list[np.ndarray]:
    bases = bases_from_product(ctx.inputs["modal_bases"])
    return [bases[f"L{i}"].m2c for i in range(len(ctx.cfg.reconstruction))]


def layer_variances(ctx: StageContext) -> list[np.ndarray]:
    """The layers' KL variances (their degenerate clusters are kept or dropped whole)."""
    bases = bases_from_product(ctx.inputs["modal_bases"])
    out = []
    for i in range(len(ctx.cfg.reconstruction)):
        v = bases[f"L{i}"].variances
        if v is None:
            raise ValueError(f"modal_bases layer L{i} stores no KL variances")
        out.append(v)
    return out


def _ref(ctx: StageContext) -> StageResult:
    cfg = ngs_frame(ctx.cfg, ctx.conditions)
    m2c = layer_m2c(ctx)
    r, kept = ref_reconstructor(cfg, layer_m2c=m2c, layer_variances=layer_variances(ctx))
    _, _, counts = ref_interaction(cfg, layer_m2c=m2c)
    return StageResult(
        {
            "R": Dataset(r, "m/rad", ("layer_mode", "slope")),
            "observed": Dataset(np.asarray(kept, dtype=np.int64), "1", ("mode",)),
            "modes_per_layer": Dataset(np.asarray(counts, dtype=np.int64), "1", ("layer",)),
        },
        {"wfs": [w.name for w in ref_sensors(cfg)], "diagnostics": conditioning(r, kept)},
    )


def _slopes(cfg, sensors) -> int:
    return sum(derived.n_slopes(cfg, w) for w in sensors)


def lo_estimate(cfg, validity=None) -> Estimate:
    """LO reconstructor of the sensors valid in ``validity`` (all when ``None``): the
    weighted least-squares solve over their slopes, and ``R`` written at the width of
    every LO slope (float64); with all sensors valid (the ``lo_reconstructor`` product),
    the combiner too: fits of the LO modes (3 on the lowest DM, the plate-scale
    quadratics on the others) on each DM."""
    sensors = lo_sensors(cfg)
    valid = [w for w, ok in zip(sensors, validity or [True] * len(sensors), strict=True) if ok]
    k = len(LO_MODES)
    memory, flops = least_squares(max(_slopes(cfg, valid), 1), k)
    memory += 8.0 * k * _slopes(cfg, sensors)
    if validity is None:
        for dm in cfg.dms:
            m, f = plane_fit(len(derived.dm_actuator_positions(cfg, dm)), 3)
            memory, flops = max(memory, m), flops + f
    return Estimate(memory, flops)


def ref_estimate(cfg, validity=None) -> Estimate:
    """Ref reconstructor of the sensors valid in ``validity`` (all when ``None``): the
    layers' modal bases held, the Ref interaction (slopes × kept layer modes, about
    :data:`~morfeo_calib.pipeline.cost_models.ACTUATORS_PER_SAMPLE` actuators per slope
    sample through the bases), its MMSE solve and ``R`` at the width of every Ref
    slope."""
    sensors = ref_sensors(cfg)
    valid = [w for w, ok in zip(sensors, validity or [True] * len(sensors), strict=True) if ok]
    s, n = max(_slopes(cfg, valid), 1), sum(ref_mode_counts(cfg))
    item = 4 if cfg.compute.dtype == "float32" else 8
    bases = sum(
        8 * len(derived.layer_grid_positions(cfg, ly)) * ly.n_modes for ly in cfg.reconstruction
    )
    memory, flops = least_squares(s, n, item)
    memory += 8.0 * n * _slopes(cfg, sensors)
    return Estimate(bases + memory, flops + 2.0 * s * n * ACTUATORS_PER_SAMPLE)


LO_RECONSTRUCTOR = ProductType(
    "lo_reconstructor",
    1,
    "Low-order (NGS tip-tilt / focus) reconstructor from LO WFS slopes to LO modes.",
    datasets=(
        DatasetSpec("R", "1/rad", ("lo_mode", "slope"), "LO reconstructor, all sensors valid"),
        DatasetSpec("D", "rad", ("slope", "lo_mode"), "LO interaction matrix"),
        DatasetSpec("observed", "1", ("mode",), "indices of the observed LO modes"),
        DatasetSpec("dc_weights", "1", ("sensor",), "tip-tilt DC weights"),
        DatasetSpec("combiner/*", "m", ("actuator", "lo_mode"), "LO modes -> DM commands"),
    ),
)
REF_RECONSTRUCTOR = ProductType(
    "ref_reconstructor",
    1,
    "Reference (truth-sensing) reconstructor from reference WFS slopes to slow offsets.",
    datasets=(
        DatasetSpec("R", "m/rad", ("layer_mode", "slope"), "Ref reconstructor"),
        DatasetSpec("observed", "1", ("mode",), "indices of the kept layer modes"),
        DatasetSpec("modes_per_layer", "1", ("layer",), "modes kept per layer"),
    ),
)

LO_STAGE = Stage(
    "lo_reconstructor",
    LO_RECONSTRUCTOR,
    _lo,
    reads=NGS_READS,
    conditions=("field_rotation_deg",),
    # 2: NGS slope noise of the windowed CoG (ngs_centroiding), not the whole subaperture
    version=2,
    description="LO reconstructor (tip-tilt, plate scale, rotation, focus) and combiner.",
    estimate=lo_estimate,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("lo_lut_*", *LOOP_CHECKS),
        reason="the RTC's LO combiner (LO modes to DM commands) and tip-tilt DC weights: "
        "every LO pattern's closure through the combiner on the runner's own NGS "
        "interaction, and the LO loop closed",
    ),
)
REF_STAGE = Stage(
    "ref_reconstructor",
    REF_RECONSTRUCTOR,
    _ref,
    # compute.dtype: the Ref interaction blocks are cast to it (interaction_block);
    # zenith angle: the Ref slope-noise weights (r0 along the line of sight)
    reads=NGS_READS + ("reconstruction", "compute.dtype", "atmosphere.zenith_angle_deg"),
    inputs=("modal_bases",),
    conditions=("field_rotation_deg",),
    # 2: degenerate KL clusters kept or dropped whole (multirate.lut.observable_modes)
    # 3: NGS slope noise of the windowed CoG (ngs_centroiding)
    version=3,
    description="Ref (truth-sensing) reconstructor, ~50 modes per layer.",
    estimate=ref_estimate,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("ref_lut_*", "ref_step_gain_error", *LOOP_CHECKS),
        reason="its Ref modes per layer set the RTC's layer embedding E of the Ref offsets "
        "(Π P E): every Ref pattern's gain and sign through it, the Ref loop's step and the "
        "closed loop",
    ),
)
