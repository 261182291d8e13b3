"""Stage ``temporal_filters``: the configured controllers as numerator/denominator.

Convention (see :mod:`morfeo_calib.control.transfer`): polynomials in z⁻¹ in increasing
powers, ``den[0] = 1``; the controller maps the measured residual e[k] to the command
c[k] (difference equation c[k] = Σ bᵢ e[k−i] − Σ_{j≥1} aⱼ c[k−j]); the plant is a delay
of ``delay_frames`` frames. For each loop the product also holds the closure gain ramp
(the factor multiplying the controller input, frame by frame), designed so that the
ramped step transient does not exceed the abrupt one
(:func:`~morfeo_calib.control.ramp.design_ramp`, at most ``closure_ramp_frames`` long;
metadata ``ramps``: shape, length, both peaks) and, in its metadata, the
loop analysis (‖S‖∞, margins, bandwidth, maximum stable gain, robust gain interval,
noise variance gain) of the loops *as the runner closes them* (the LO tip-tilt filter
inside the multirate complementary filter when the LO WFSs run at different rates;
``lo_tip_tilt/tracking_gain`` is its g_track, ``loops.lo.tracking_gain``).

:func:`polc_result` is the ``polc`` stage's adapter: ``H = I − Mc D_DM`` from the stored
command matrix, and the multivariable analysis of the HO loop it closes
(:mod:`morfeo_calib.control.multivariable`) in the metadata (``loop_analysis``).
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.control.adapters import (
    analyze_config,
    configured_loops,
    from_controller,
    lo_multirate,
    lo_tip_tilt_transfer,
)
from morfeo_calib.control.multivariable import analyze_loop_matrix, loop_matrix, loop_matrix_from
from morfeo_calib.control.ramp import design_ramp
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import LOOP_CHECKS, DatasetSpec, GateCoverage, ProductType


def compute(ctx: StageContext) -> StageResult:
    datasets: dict[str, Dataset] = {}
    analysis = {k: a.to_dict() for k, a in analyze_config(ctx.cfg).items()}
    datasets["lo_tip_tilt/tracking_gain"] = Dataset(
        np.asarray(ctx.cfg.loops.lo.tracking_gain), "1", ()
    )
    ramps = {}
    multirate = lo_multirate(ctx.cfg)
    for name, (loop, controller) in configured_loops(ctx.cfg).items():
        tf = from_controller(controller)
        num = np.asarray(tf.num, dtype=float)  # the gain is already in num
        den = np.asarray(tf.den, dtype=float)
        closed = tf
        if name == "lo_tip_tilt":  # as the runner closes it (complementary filter)
            closed = lo_tip_tilt_transfer(tf, ctx.cfg.loops.lo.tracking_gain, multirate)
        design = design_ramp(closed, loop.delay_frames, loop.closure_ramp_frames)
        ramps[name] = design.to_json()
        ramp = design.ramp
        datasets[f"{name}/num"] = Dataset(num, "1", ("z_inverse_power",))
        datasets[f"{name}/den"] = Dataset(den, "1", ("z_inverse_power",))
        datasets[f"{name}/gain_ramp"] = Dataset(ramp, "1", ("frame",))
        datasets[f"{name}/rate_hz"] = Dataset(np.asarray(loop.rate_hz), "Hz", ())
        datasets[f"{name}/delay_frames"] = Dataset(np.asarray(loop.delay_frames), "frame", ())
    return StageResult(
        datasets,
        {
            "convention": "H(z) = sum(num[i] z^-i) / sum(den[j] z^-j), den[0] = 1; "
            "residual -> command; plant z^-delay_frames",
            "analysis": analysis,
            "ramps": ramps,
        },
    )


TEMPORAL_FILTERS = ProductType(
    "temporal_filters",
    1,
    "Temporal controller coefficients (integrator, IIR, complementary filters) per loop.",
    datasets=(
        DatasetSpec("*/num", "1", ("z_inverse_power",), "controller numerator (gain included)"),
        DatasetSpec("*/den", "1", ("z_inverse_power",), "controller denominator, den[0] = 1"),
        DatasetSpec("*/gain_ramp", "1", ("frame",), "closure gain ramp"),
        DatasetSpec("*/rate_hz", "Hz", (), "loop frame rate"),
        DatasetSpec("*/delay_frames", "frame", (), "plant delay"),
        DatasetSpec(
            "lo_tip_tilt/tracking_gain", "1", (), "g_track of the complementary tip-tilt filter"
        ),
    ),
)

STAGE = Stage(
    name="temporal_filters",
    product_type=TEMPORAL_FILTERS,
    compute=compute,
    reads=("loops", "wfs", "validation.max_sensitivity_peak"),
    description="Controllers of the HO, LO and Ref loops, with their closure ramps.",
    version=2,  # 2: closure ramps designed (raised cosine / linear, peak ≤ abrupt)
    estimate=lambda cfg: Estimate(memory_bytes=1e5, flops=1e6),
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        (
            "temporal_filters_*",
            "*_worst_mode_sensitivity_peak",
            "*_unstable_modes",
            "ref_step_gain_error",
            *LOOP_CHECKS,
        ),  # fmt: skip
        reason="each loop's filter against the configured controller, plant and ramp, its "
        "loop analysis, and every loop closed with it in the runner",
    ),
)


def ho_loop_analysis(
    cfg, mc: np.ndarray, d_dm: np.ndarray, h: np.ndarray | None, *, md: np.ndarray | None = None
):
    """The multivariable analysis of the HO loop ``cfg.loops.ho`` closes with these
    products (:func:`~morfeo_calib.control.multivariable.loop_matrix` of its law);
    ``md``: ``Mc D_DM`` (float64) when already formed."""
    ho = cfg.loops.ho
    m = loop_matrix(ho.law, mc, d_dm, h) if md is None else loop_matrix_from(ho.law, md, h)
    return analyze_loop_matrix(
        from_controller(ho.controller),
        ho.delay_frames,
        m,
        s_max=cfg.validation.max_sensitivity_peak,
    )


def polc_result(cfg, mc: np.ndarray, d_dm: np.ndarray) -> StageResult:
    """The ``polc`` product: ``H = I − Mc D_DM``, ``D_DM`` and the HO loop analysis
    (``Mc D_DM`` formed once, float64, for all three)."""
    from morfeo_calib.projection.command import polc_from_command

    md = np.asarray(mc, dtype=np.float64) @ np.asarray(d_dm, dtype=np.float64)
    h = polc_from_command(mc, d_dm, md=md)
    ev = np.linalg.eigvals(md)  # eigenvalues of Mc D_DM
    return StageResult(
        {
            "H": Dataset(h, "1", ("dm_mode", "dm_mode")),
            "D_DM": Dataset(np.asarray(d_dm), "rad/m", ("slope", "dm_mode")),
        },
        {
            "definition": "H = I - Mc D_DM",
            "mc_d_eigenvalue_max_abs": float(np.max(np.abs(ev))),
            "mc_d_eigenvalue_min_real": float(np.min(ev.real)),
            "loop_analysis": {
                "law": cfg.loops.ho.law,
                **ho_loop_analysis(cfg, mc, d_dm, h, md=md).to_dict(),
            },
        },
    )
