"""The verdicts of one closed-loop run: the gate's thresholds and loop checks.

:class:`GateThresholds` (the limits, from the configuration's ``validation``) and
:func:`checks_of` (the named checks of a :class:`~morfeo_calib.runner.loop.LoopResult`),
with the figures they compare: the field residual and tip-tilt ratios over the open loop,
the airmass-scaled Strehl threshold, the configuration's plant (:func:`config_plant`)
and the ratio to a paired reference run. Shared by the nominal gate
(:mod:`~morfeo_calib.runner.gate`) and the degraded patterns'
(:mod:`~morfeo_calib.runner.degraded_loop`); the numbers behind the thresholds are in
:mod:`~morfeo_calib.runner.gate`'s docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.loop import LoopProducts, LoopResult


@dataclass(frozen=True)
class GateThresholds:
    """Pass/fail limits of the gate (module docstring for the numbers behind them).

    * ``max_field_residual_ratio``: time-averaged closed-loop WFE, tip-tilt removed, RMS
      over the science-field directions, over the open-loop one (same frames) — ≤ 0.85.
    * ``min_field_strehl``: lowest K-band Maréchal Strehl (tip-tilt removed) over the
      science-field directions — ≥ 0.02.
    * ``max_command_growth`` / ``max_residual_growth``: RMS over the last quarter of the
      averaging window over that of its first quarter, of the HO command norm and of
      the field residual — ≤ 2.0 each.
    * ``max_dm_interaction_mismatch``: per DM, relative Frobenius difference between the
      products' ``D_DM`` (LGS slopes × DM modes) and the runner's own noise-free
      measurement of the same modes on its independent model at this elevation, with its
      true mis-registration, extrapolated to zero pixel size (the runner's sampling and a
      twice finer one) — ≤ 0.06. Correct mini products: 0.0045 (M4), 0.0023 (DM2),
      0.0011 (DM1) at 30° – 85° (0.034 / 0.010 / 0.005 before the extrapolation: the
      runner's first-order sampling error, 0.104 on the full-scale M4 at oversampling 1,
      which failed correct products); products of the 30° node at 60°: 0.015 / 0.093 /
      0.163; an M4 really shifted by half a pitch: 0.80, by a tenth of a pitch: 0.16.
    * ``max_field_tip_tilt_ratio``: the tip-tilt part of the closed-loop WFE (the
      quadrature difference of total and tip-tilt-removed), RMS over the field, over the
      open loop's — ≤ 1.0 (the NGS loops, checked on their own: they must reduce the
      field tip-tilt; 0.8 until the sweep of bench/results/gate_margins.json found 0.854
      for correct products at 30°, seed 7; range 0.17 – 0.85 there).
    * ``max_reference_residual_ratio``: the products' field WFE (tip-tilt removed) over
      that of the paired reference (:mod:`~morfeo_calib.runner.reference`: the runner's
      own MMSE, same seed, screens, noise and disturbances) — check
      ``reference_residual_ratio``; ``max_reference_model_residual_ratio``: the products'
      static reconstructor's expected residual under the runner's statistics over the
      optimum's — ``reference_model_residual_ratio``.
    * ``max_lo_pattern_tip_tilt_ratio`` / ``lo_pattern_segment_frames``: the pattern run
      (:mod:`~morfeo_calib.runner.pattern_checks`; 0 frames, the default: none).
    * ``ref_step_check``: the Ref loop's accelerated step response
      (:mod:`~morfeo_calib.runner.ref_step`, check ``ref_step_gain_error``: the fitted
      loop gain within a factor 2 of the configured one).
    * ``steps`` / ``settle_frames``: run length and settling (frames at the HO rate);
      ``settle_frames=None`` is the gain-ramp length plus a quarter of the run, at most
      half of it.

    The defaults are those of the configuration's ``validation`` section
    (:class:`~morfeo_calib.config.models.Validation`); :meth:`from_config` reads a
    configuration's own, the dataclass stays for programmatic use.
    """

    max_field_residual_ratio: float = 0.85
    min_field_strehl: float = 0.02
    max_command_growth: float = 2.0
    max_residual_growth: float = 2.0
    max_dm_interaction_mismatch: float = 0.06
    max_field_tip_tilt_ratio: float = 1.0
    max_reference_residual_ratio: float = 1.5
    max_reference_model_residual_ratio: float = 1.355
    max_lo_pattern_tip_tilt_ratio: float = 2.0
    lo_pattern_segment_frames: int = 0
    ref_step_check: bool = True
    steps: int = 400
    settle_frames: int | None = None

    @classmethod
    def from_config(cls, cfg: SystemConfig) -> GateThresholds:
        """The thresholds and run length of ``cfg.validation``."""
        v = cfg.validation
        return cls(
            max_field_residual_ratio=float(v.max_field_residual_ratio),
            min_field_strehl=float(v.min_field_strehl),
            max_command_growth=float(v.max_command_growth),
            max_residual_growth=float(v.max_residual_growth),
            max_dm_interaction_mismatch=float(v.max_dm_interaction_mismatch),
            max_field_tip_tilt_ratio=float(v.max_field_tip_tilt_ratio),
            max_reference_residual_ratio=float(v.max_reference_residual_ratio),
            max_reference_model_residual_ratio=float(v.max_reference_model_residual_ratio),
            max_lo_pattern_tip_tilt_ratio=float(v.max_lo_pattern_tip_tilt_ratio),
            lo_pattern_segment_frames=int(v.lo_pattern_segment_frames),
            ref_step_check=bool(v.ref_step_check),
            steps=int(v.steps),
            settle_frames=None if v.settle_frames is None else int(v.settle_frames),
        )


def field_residual_ratio(result: LoopResult) -> float:
    """Closed/open-loop WFE (tip-tilt removed), RMS over the field; ``inf`` if diverged."""
    if result.diverged:
        return math.inf
    ol = result.field_mean(result.open_loop_wfe_tt_removed_nm)
    return result.field_mean(result.wfe_tt_removed_nm) / ol if ol > 0 else math.inf


def checks_of(
    result: LoopResult, steps: int, th: GateThresholds, products: tuple[str, ...] = ()
) -> tuple[GateCheck, ...]:
    """The gate's checks of one loop run; ``products``: the store keys of what the loop
    applied (:func:`~morfeo_calib.runner.coverage.loop_keys`)."""
    f = result.in_field
    strehl = float(np.min(result.strehl_tt_removed[f])) if not result.diverged else 0.0
    p = products
    return (
        _check("loop_stable_frames", result.frames_run, steps, ">=", "frame", p),
        _check("field_residual_ratio_tt_removed", field_residual_ratio(result),
               th.max_field_residual_ratio, "<=", products=p),
        _check("field_strehl_k_tt_removed_min", strehl, th.min_field_strehl, ">=", products=p),
        _check("command_growth", result.command_growth, th.max_command_growth, "<=", products=p),
        _check("residual_growth", result.residual_growth, th.max_residual_growth, "<=",
               products=p),
        _check("field_tip_tilt_ratio", field_tip_tilt_ratio(result),
               th.max_field_tip_tilt_ratio, "<=", products=p),
    )  # fmt: skip


def field_tip_tilt_ratio(result: LoopResult) -> float:
    """Closed/open-loop tip-tilt WFE, RMS over the field; ``inf`` if diverged."""
    if result.diverged:
        return math.inf
    ol = result.field_mean(result.open_loop_tip_tilt_nm)
    return result.field_mean(result.tip_tilt_nm) / ol if ol > 0 else math.inf


def strehl_threshold_at(cfg: SystemConfig, strehl_min: float, elevation_deg: float) -> float:
    """The Strehl threshold (given at the configuration's own zenith angle) at another
    elevation: the residual variance of a turbulence-limited loop scales with the
    airmass ``X``, so a Maréchal Strehl ``exp(−σ²)`` scales as ``S^(X/X_ref)`` (0.02 at
    60° is 0.0012 at 30°; the campaign's false positive at 30° was 0.0186 < 0.02)."""
    x = 1.0 / math.cos(math.radians(zenith_from_elevation(elevation_deg)))
    x_ref = 1.0 / math.cos(math.radians(cfg.atmosphere.zenith_angle_deg))
    return float(strehl_min ** (x / x_ref)) if strehl_min > 0 else 0.0


def config_plant(cfg: SystemConfig, products: LoopProducts) -> LoopProducts:
    """``products`` with every loop's rate and delay taken from the configuration: the
    runner simulates the telescope's plant, never the one a product claims (the claims
    are checked by :mod:`~morfeo_calib.runner.algebraic_checks`)."""

    def plant(spec, loop):
        if spec is None:
            return None
        return replace(spec, rate_hz=float(loop.rate_hz), delay_frames=float(loop.delay_frames))

    lo, tr = products.lo, products.truth
    if lo is not None:
        lo = replace(lo, tip_tilt=plant(lo.tip_tilt, cfg.loops.lo),
                     focus=plant(lo.focus, cfg.loops.lo))  # fmt: skip
    if tr is not None:
        tr = replace(tr, controller=plant(tr.controller, cfg.loops.ref))
    return replace(
        products,
        ho=plant(products.ho, cfg.loops.ho),
        lo_tip_tilt=plant(products.lo_tip_tilt, cfg.loops.lo),
        lo=lo,
        truth=tr,
    )


def residual_ratio(result: LoopResult, ref: LoopResult) -> float:
    """The products' field residual (TT removed) over the reference's; ``inf`` if the
    products diverged, 0 if only the reference did."""
    if result.diverged:
        return math.inf
    if ref.diverged:
        return 0.0  # the reference failed, not the products (the other checks judge them)
    den = ref.field_mean(ref.wfe_tt_removed_nm)
    return result.field_mean(result.wfe_tt_removed_nm) / den if den > 0 else math.inf
