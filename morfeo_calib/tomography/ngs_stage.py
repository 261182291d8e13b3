"""Stages of the NGS loops: ``lo_reconstructor``, ``ref_reconstructor`` and the multirate
look-up tables ``multirate_lut`` (seed Sec. "Multi-rate Control and Partial
Reconstruction").

* ``lo_reconstructor``: ``R[lo_mode, slope]`` over the LO WFS slopes (config order) for
  all sensors valid, the LO interaction ``D[slope, lo_mode]``, the combiner
  ``combiner/<DM>`` [m of command per unit of LO mode] (tip-tilt and focus on M4, plate
  scale as M4/DM1 counter-compensated quadratics) and the tip-tilt DC weights.
* ``ref_reconstructor``: ``R[layer_mode, slope]`` over the Ref WFS slopes, ~50 modes per
  layer (those the three Ref WFS can separate), all sensors valid.
* ``multirate_lut``: a fan-out, one product per (loop, validity pattern), catalogued by
  the conditions ``loop`` (``lo`` | ``ref``) and ``validity`` (one bool per sensor of that
  loop, config order): the matrix the RTC applies when exactly those sensors delivered a
  frame. The 10× rule is applied: a sensor slower than the fastest valid one by more
  than 10× is dropped from the fast modes (``effective_validity``). Rows of modes the
  pattern cannot observe are exactly zero.
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.modes.stage import DM_GEOMETRY_READS, bases_from_product
from morfeo_calib.multirate.lut import all_patterns, fast_pattern
from morfeo_calib.pipeline.stage import Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.schedule.conditions import ngs_frame
from morfeo_calib.schedule.ngs_cache import lo_combiner
from morfeo_calib.tomography.low_order import (
    LO_MODES,
    lo_dc_weights,
    lo_interaction,
    lo_reconstructor,
    lo_sensors,
)
from morfeo_calib.tomography.truth import ref_interaction, ref_reconstructor, ref_sensors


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
    *DM_GEOMETRY_READS,
    "atmosphere.seeing_arcsec",
    "atmosphere.r0_m",
    "atmosphere.reference_wavelength_nm",
    "atmosphere.outer_scale_m",
)


def _lo(ctx: StageContext) -> StageResult:
    cfg = ngs_frame(ctx.cfg, ctx.conditions)
    r, observed = lo_reconstructor(cfg)
    d, _ = lo_interaction(cfg)
    out = {
        "R": Dataset(r, "1/rad", ("lo_mode", "slope")),
        "D": Dataset(d, "rad", ("slope", "lo_mode")),
        "observed": Dataset(np.asarray(observed, dtype=np.int64), "1", ("mode",)),
        "dc_weights": Dataset(lo_dc_weights(cfg, (True,) * len(lo_sensors(cfg))), "1", ("sensor",)),
    }
    for dm, c in lo_combiner(ctx.cfg).items():  # DM geometry only (memoised)
        out[f"combiner/{dm}"] = Dataset(c, "m", ("actuator", "lo_mode"))
    return StageResult(
        out,
        {
            "modes": list(LO_MODES),
            "wfs": [w.name for w in lo_sensors(cfg)],
            "diagnostics": conditioning(r, observed),
        },
    )


def _layer_m2c(ctx: StageContext) -> list[np.ndarray]:
    bases = bases_from_product(ctx.inputs["modal_bases"])
    return [bases[f"L{i}"].m2c for i in range(len(ctx.cfg.reconstruction))]


def _ref(ctx: StageContext) -> StageResult:
    cfg = ngs_frame(ctx.cfg, ctx.conditions)
    m2c = _layer_m2c(ctx)
    r, kept = ref_reconstructor(cfg, layer_m2c=m2c)
    _, _, counts = ref_interaction(cfg, layer_m2c=m2c)
    return StageResult(
        {
            "R": Dataset(r, "m/rad", ("layer_mode", "slope")),
            "observed": Dataset(np.asarray(kept, dtype=np.int64), "1", ("mode",)),
            "modes_per_layer": Dataset(np.asarray(counts, dtype=np.int64), "1", ("layer",)),
        },
        {"wfs": [w.name for w in ref_sensors(cfg)], "diagnostics": conditioning(r, kept)},
    )


def _variants(cfg) -> list[dict]:
    out = []
    for loop, sensors in (("lo", lo_sensors(cfg)), ("ref", ref_sensors(cfg))):
        out += [{"loop": loop, "validity": list(p)} for p in all_patterns(len(sensors))]
    return out


def _lut(ctx: StageContext) -> StageResult:
    cfg = ngs_frame(ctx.cfg, ctx.conditions)
    loop = ctx.conditions["loop"]
    validity = tuple(bool(v) for v in ctx.conditions["validity"])
    sensors = lo_sensors(cfg) if loop == "lo" else ref_sensors(cfg)
    eff = fast_pattern(validity, [w.frame_rate_hz for w in sensors])
    if loop == "lo":
        r, observed = lo_reconstructor(cfg, eff)
    else:
        r, observed = ref_reconstructor(cfg, eff, layer_m2c=_layer_m2c(ctx))
    out = {
        "R": Dataset(r, "1/rad" if loop == "lo" else "m/rad", ("mode", "slope")),
        "observed": Dataset(np.asarray(observed, dtype=np.int64), "1", ("mode",)),
        "effective_validity": Dataset(np.asarray(eff), "1", ("sensor",)),
    }
    if loop == "lo":
        out["dc_weights"] = Dataset(lo_dc_weights(cfg, validity), "1", ("sensor",))
    return StageResult(
        out, {"wfs": [w.name for w in sensors], "diagnostics": conditioning(r, observed)}
    )


STAGES = (
    Stage(
        "lo_reconstructor",
        "lo_reconstructor",
        _lo,
        reads=NGS_READS,
        conditions=("field_rotation_deg",),
        description="LO reconstructor (tip-tilt, plate scale, rotation, focus) and combiner.",
    ),
    Stage(
        "ref_reconstructor",
        "ref_reconstructor",
        _ref,
        reads=NGS_READS + ("reconstruction",),
        inputs=("modal_bases",),
        conditions=("field_rotation_deg",),
        description="Ref (truth-sensing) reconstructor, ~50 modes per layer.",
    ),
    Stage(
        "multirate_lut",
        "multirate_lut",
        _lut,
        reads=NGS_READS + ("reconstruction",),
        inputs=("modal_bases",),
        conditions=("loop", "validity", "field_rotation_deg"),
        variants=_variants,
        description="One LO / Ref reconstructor per sensor-validity pattern.",
    ),
)
