"""Stages of the projection onto the DMs: ``virtual_to_physical``, ``projection``,
``command_matrix``, ``polc`` and ``degraded_command_matrix`` (seed Eq. comm_mat,
Appendix C).

* ``projection``: ``P[dm_mode, layer_mode]`` over the seed Table 4 directions
  (conditions-free: layers and DMs sit at fixed distances along the line of sight).
* ``command_matrix``: ``Mc = Π · P · R · F_TTF`` [m RMS of DM mode per rad]; ``Π`` is the
  identity until a mis-registration estimate exists.
* ``polc``: ``H = I − Mc D_DM`` (DM modes × DM modes; ``D_DM`` of the physical DMs), built
  from the stored ``Mc`` so that the runner's ``−Mc s − H m`` is exactly
  ``−Mc (s − D_DM m) − m`` (:func:`~morfeo_calib.projection.command.polc_from_command`),
  and, in its metadata, the multivariable analysis of the HO loop it closes
  (:func:`~morfeo_calib.control.stage.polc_result`).
* ``degraded_command_matrix``: a fan-out over the LGS validity patterns with one or two
  LGS missing, each an exact Woodbury update from the nominal ``PiPR`` and the whitened
  slope-space matrix ``slope_space_matrix`` (no new MMSE solve); product type
  ``command_matrix`` with the extra condition ``lgs_validity``. ``Mc`` keeps the full
  slope width, with zero columns for the missing WFS; ``H`` is its POLC matrix. The MMSE
  solves depend on the layer interaction only, so a new DM placement rebuilds ``Mc`` and
  ``H`` and keeps every reconstructor.

``virtual_to_physical``: ``Π_misreg`` per DM.

The projection works on ideal (virtual) DMs — the nominal actuator grids. A physical DM
is mis-registered by ``dms[i].misregistration`` (or, later, a SPRINT estimate); ``Π``
fits each ideal modal shape with the physical DM's modal shapes, in the least-squares
sense over the DM's meta-pupil (:func:`~morfeo_calib.projection.misreg.virtual_to_physical`),
so that physical commands ``Π c`` reproduce the ideal surface. Datasets ``<DM>/Pi``
(physical mode × ideal mode, [m/m]); the identity when the DM is not mis-registered. A
post-focal DM is also turned by the node's ``pfdm_rotation_deg`` (the condition of this
stage; :func:`~morfeo_calib.schedule.conditions.dm_placement`).
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.pipeline.cost_models import ACTUATORS_PER_SAMPLE, SAMPLES_PER_ACTUATOR
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import LOOP_CHECKS, DatasetSpec, GateCoverage, ProductType
from morfeo_calib.projection.command import command_matrix, polc_from_command
from morfeo_calib.projection.fitting import factored_cost, factored_projection_from_config
from morfeo_calib.projection.misreg import virtual_to_physical
from morfeo_calib.projection.overlaps import ZonalPlane
from morfeo_calib.schedule.conditions import dm_placement
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.degraded import degraded_command, update_condition_bound
from morfeo_calib.tomography.stage import (
    CENTROIDS,
    NOISE_READS,
    degraded_flops,
    degraded_memory,
    layer_names,
    lgs_names,
    lgs_patterns,
    lgs_sizes,
    slope_space_from_product,
    stacked,
    ttf_from_product,
    valid_lgs,
)


def dm_names(cfg) -> list[str]:
    """Names of the DMs, config order."""
    return [dm.name for dm in cfg.dms]


def _compute(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    bases = bases_from_product(ctx.inputs["modal_bases"])
    planes = plane_models(cfg)
    out = {}
    meta = {}
    for dm in cfg.dms:
        pm = planes[dm.name]
        m2c = bases[dm.name].m2c
        mis = dm_placement(cfg, dm, ctx.conditions)
        if mis.is_identity:
            pi = np.eye(m2c.shape[1])
        else:
            spacing = 0.25 * dm.pitch_m
            pts, w, _, _ = plane_grid_samples(pm.metapupil_m, pm.inner_diameter_m, spacing)
            ideal = influence_matrix(pm.positions, pm.influence, pts) @ m2c
            seen = mis.beam_to_dm()(pts)  # where each beam point falls on the physical DM
            physical = influence_matrix(pm.positions, pm.influence, seen) @ m2c
            pi = virtual_to_physical(ideal, physical, pixel_weights=w)
        out[f"{dm.name}/Pi"] = Dataset(pi, "m/m", ("physical_mode", "ideal_mode"))
        meta[dm.name] = {"identity": mis.is_identity}
    return StageResult(out, {"dms": meta})


# ----------------------------------------------------------------------- projection


def _pupil_points(cfg) -> tuple[np.ndarray, np.ndarray]:
    """Pupil sample points (n, 2) [m] and their transmission weights."""
    n = cfg.telescope.pupil_samples
    mask = derived.pupil(cfg).mask(n)
    c = (np.arange(n) - 0.5 * (n - 1)) * (cfg.telescope.diameter_m / n)
    xx, yy = np.meshgrid(c, c)
    return np.column_stack([xx[mask], yy[mask]]), np.ones(int(mask.sum()))


def _projection(ctx: StageContext) -> StageResult:
    """``P`` through the zonal factorisation (sparse influence samples per direction, the
    modal bases once: :func:`~morfeo_calib.projection.fitting.factored_normal_equations`)."""
    cfg = ctx.cfg
    bases = bases_from_product(ctx.inputs["modal_bases"])
    planes = plane_models(cfg)
    pts, w = _pupil_points(cfg)
    layers, dms = layer_names(cfg), dm_names(cfg)

    def zonal(name: str) -> ZonalPlane:
        pm = planes[name]
        return ZonalPlane(pm.positions, pm.influence, pm.distance_m)

    proj = factored_projection_from_config(
        cfg,
        pts,
        [zonal(n) for n in dms],
        [zonal(n) for n in layers],
        [bases[n].m2c for n in dms],
        [bases[n].m2c for n in layers],
        pixel_weights=w,
    )
    return StageResult(
        {"P": Dataset(proj.p, "m/m", ("dm_mode", "layer_mode"))},
        {
            "lambda_max": proj.lambda_max,
            "tikhonov": proj.tikhonov,
            "directions": int(len(derived.projection_directions(cfg)[1])),
        },
    )


def _est_projection(cfg) -> Estimate:
    """:func:`~morfeo_calib.projection.fitting.factored_cost` of the configured planes."""
    planes = plane_models(cfg)
    n_pix = len(_pupil_points(cfg)[1])

    def sizes(names):
        return [(planes[n].n_actuators, planes[n].n_modes) for n in names]

    mem, flops = factored_cost(
        n_pix,
        sizes(layer_names(cfg)),
        sizes(dm_names(cfg)),
        len(derived.projection_directions(cfg)[1]),
    )
    return Estimate(mem, flops)


# ----------------------------------------------------------------------- command matrix


#: What the POLC and degraded stages read of the interaction product (``D_DM`` blocks).
DM_BLOCKS = ("dm/*/*/modal",)


def pi_block(cfg, product: Product) -> np.ndarray | None:
    """Block-diagonal ``Π_misreg`` over the DMs (``None`` when every block is identity)."""
    import scipy.linalg as sla

    if all(product.metadata["dms"][d]["identity"] for d in dm_names(cfg)):
        return None
    return sla.block_diag(*[product.datasets[f"{d}/Pi"].data for d in dm_names(cfg)])


def _command(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    r = ctx.input_array("reconstructor", "R")
    p = ctx.input_array("projection", "P")
    ttf = ttf_from_product(cfg, ctx.inputs["layer_interaction"])
    pi = pi_block(cfg, ctx.inputs["virtual_to_physical"])
    q = command_matrix(r, p=p, pi=pi)  # Π P R, before F_TTF: the degraded updates' factor
    mc = ttf.apply_right(q)
    return StageResult(
        {
            "Mc": Dataset(np.ascontiguousarray(mc), "m/rad", ("dm_mode", "slope")),
            "PiPR": Dataset(np.ascontiguousarray(q), "m/rad", ("dm_mode", "slope")),
        },
        {
            "factors": ["Pi_misreg" if pi is not None else "Pi_misreg = I", "P", "R", "F_TTF"],
            "wfs": lgs_names(cfg),
            "dms": dm_names(cfg),
        },
    )


def _polc(ctx: StageContext) -> StageResult:
    from morfeo_calib.control.stage import polc_result

    d_dm = stacked(ctx.inputs["interaction"], "dm", lgs_names(ctx.cfg), dm_names(ctx.cfg))
    return polc_result(ctx.cfg, ctx.input_array("command_matrix", "Mc"), d_dm)


def _degraded(ctx: StageContext) -> StageResult:
    """Mc (full slope width, zero columns for the missing LGS) and H of one pattern.

    ``Π P R_K = (Π P R)[:, K] + (Y B̂_MK) W_K`` with ``Y = (Π P R)[:, M] W_M⁻¹ Ŝ⁻¹``,
    from the nominal command matrix's ``PiPR`` and the whitened slope-space matrix
    (:func:`~morfeo_calib.tomography.degraded.degraded_command`): exact, with no new
    MMSE solve and no degraded ``R_K``. Then ``Mc_K = Π P R_K F_TTF,K`` (the nominal
    TTF filter restricted to the valid LGS: it is block diagonal over the WFS) and
    ``H = I − Mc_K D_DM,K``.
    """
    cfg = ctx.cfg
    keep = valid_lgs(cfg, ctx)
    lgs = lgs_names(cfg)
    present = [bool(v) for v in ctx.conditions["lgs_validity"]]
    space = ctx.inputs["slope_space_matrix"]
    noise = noise_covariance(cfg, "lgs", ctx.zenith_angle_deg)
    blocks = slope_space_from_product(cfg, space)
    upd = degraded_command(ctx.input_array("command_matrix", "PiPR"), blocks, noise.parts, present)
    mc_valid = upd.q
    u = ctx.input_array("ttf_filter", "basis")  # F_TTF = I − U Uᵀ, 3 columns per LGS
    sizes = [int(x) for x in space.metadata["n_slopes"]]
    off = np.cumsum([0, *sizes])
    at = 0
    for w, ok in enumerate(present):
        if not ok:
            continue
        blk = mc_valid[:, at : at + sizes[w]]
        uw = u[off[w] : off[w + 1], 3 * w : 3 * w + 3].astype(blk.dtype, copy=False)
        blk -= (blk @ uw) @ uw.T
        at += sizes[w]
    # D_DM,K stacked straight into float64, the dtype of H's product
    d_keep = stacked(ctx.inputs["interaction"], "dm", keep, dm_names(cfg), dtype=np.float64)
    h = polc_from_command(mc_valid, d_keep)
    del d_keep
    mc = np.zeros((mc_valid.shape[0], int(off[-1])), dtype=mc_valid.dtype)
    at = 0
    for w, ok in enumerate(present):  # the kept slopes are whole WFS blocks: slice copies
        if ok:
            mc[:, off[w] : off[w + 1]] = mc_valid[:, at : at + sizes[w]]
            at += sizes[w]
    bound = update_condition_bound(space.metadata["nominal_condition_estimate"], upd.lambda_min)
    return StageResult(
        {
            "Mc": Dataset(mc, "m/rad", ("dm_mode", "slope")),
            "H": Dataset(h, "1", ("dm_mode", "dm_mode")),
        },
        {
            "missing": [w for w in lgs if w not in keep],
            "method": "woodbury update of the nominal reconstruction (whitened slope space)",
            "lambda_min": upd.lambda_min,
            # an upper bound on κ(N_K): κ(N) / λ_min(I − B̂_MM)
            "condition_estimate": bound,
            "flops": degraded_flops(cfg, present),
        },
    )


def _est_degraded(cfg, conditions) -> Estimate:
    present = conditions["lgs_validity"]
    return Estimate(degraded_memory(cfg, present), degraded_flops(cfg, present))


def _est_v2p(cfg, conditions) -> Estimate:
    """Every DM's ``Π`` (modes × modes, all held); a mis-registered DM (at these
    conditions) also samples its ideal and physical modes on a quarter-pitch grid (sparse
    influence times ``M2C``) and fits one onto the other (weighted least squares over the
    modes)."""
    held = work = flops = 0.0
    for dm in cfg.dms:
        nm = dm.n_modes
        held, flops = held + 8.0 * nm * nm, flops + float(nm * nm)
        if dm_placement(cfg, dm, conditions).is_identity:
            continue
        n_act = len(derived.dm_actuator_positions(cfg, dm))
        pts = SAMPLES_PER_ACTUATOR * n_act
        work = max(work, 16.0 * pts * nm + 12.0 * ACTUATORS_PER_SAMPLE * pts)
        flops += 4.0 * pts * ACTUATORS_PER_SAMPLE * nm + 2.0 * pts * nm * nm + nm**3 / 3
    return Estimate(held + work, flops)


def _est_polc(cfg) -> Estimate:
    """The inputs ``Mc`` (DM modes × LGS slopes) and the stacked ``D_DM``, their float64
    copies, ``Mc D_DM``, ``H`` and the loop analysis's eigen-decomposition (complex
    eigenvectors); ``2 r² m`` for the product, ``≈ 10 r³`` for the eigenvalues and
    ``≈ 25 r³`` for the eigenvectors."""
    m, _, r, b = lgs_sizes(cfg)
    memory = b * 2 * r * m + 8.0 * (2 * r * m + 3 * r * r) + 32.0 * r * r
    return Estimate(float(memory), float(2 * r * r * m + 35 * r**3))


def _est_mc(cfg) -> Estimate:
    m, n, k, b = lgs_sizes(cfg)
    return Estimate(float(b * (m * n + k * n + k * m)), float(2 * k * n * m))


VIRTUAL_TO_PHYSICAL = ProductType(
    "virtual_to_physical",
    1,
    "Π_misreg per DM: physical modal commands from ideal ones [m/m].",
    datasets=(DatasetSpec("*/Pi", "m/m", ("physical_mode", "ideal_mode"), "Π_misreg of one DM"),),
)
PROJECTION = ProductType(
    "projection",
    1,
    "Projection P[dm_command, layer_mode] from reconstructed layers to DM commands over "
    "the projection directions.",
    datasets=(DatasetSpec("P", "m/m", ("dm_mode", "layer_mode"), "layer modes -> DM modes"),),
)
COMMAND_MATRIX = ProductType(
    "command_matrix",
    1,
    "High-order command matrix Mc[dm_command, slope] [m/rad].",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("Mc", "m/rad", ("dm_mode", "slope"), "Mc = Π P R F_TTF"),
        DatasetSpec(
            "PiPR",
            "m/rad",
            ("dm_mode", "slope"),
            "Π P R before F_TTF (nominal only: the degraded updates' factor)",
            False,
        ),
        DatasetSpec(
            "H", "1", ("dm_mode", "dm_mode"), "POLC matrix (degraded patterns only)", False
        ),
    ),
)
POLC = ProductType(
    "polc",
    1,
    "Pseudo-open-loop control data: DM-to-slope matrices used to rebuild open-loop slopes.",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("H", "1", ("dm_mode", "dm_mode"), "H = I - Mc D_DM"),
        DatasetSpec("D_DM", "rad/m", ("slope", "dm_mode"), "stacked LGS x DM interaction"),
    ),
)

STAGE = Stage(
    "virtual_to_physical",
    VIRTUAL_TO_PHYSICAL,
    _compute,
    reads=("telescope", "dms", "schedule.post_focal_dms"),
    inputs=("modal_bases",),
    conditions=("pfdm_rotation_deg",),
    description="Π_misreg: ideal to physical DM commands.",
    variant_estimate=_est_v2p,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("mc_factors", "ref_lut_*", "ref_step_gain_error", *LOOP_CHECKS),
        reason="Π maps the Ref loop's offsets onto the physical DMs (Π P E) and is a factor "
        "of Mc: checked in Mc's factors, the Ref patterns' gain and the Ref loop",
    ),
)
PROJECTION_STAGE = Stage(
    "projection",
    PROJECTION,
    _projection,
    reads=("telescope", "projection"),
    inputs=("modal_bases",),
    estimate=_est_projection,
    description="Projection of layer modes onto DM modes (Table 4).",
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("mc_factors", "ref_lut_*", "ref_step_gain_error", *LOOP_CHECKS),
        reason="P maps the Ref loop's layer-mode offsets onto the DM modes (Π P E) and is a "
        "factor of Mc: checked in Mc's factors, the Ref patterns' gain and the Ref loop",
    ),
)
COMMAND_STAGE = Stage(
    "command_matrix",
    COMMAND_MATRIX,
    _command,
    reads=("wfs",),
    inputs=("reconstructor", "projection", "layer_interaction", "virtual_to_physical"),
    input_datasets={"layer_interaction": CENTROIDS},
    conditions=("elevation_deg", "pfdm_rotation_deg"),
    description="Mc = Π · P · R · F_TTF.",
    estimate=_est_mc,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        (
            "mc_factors",
            "polc_h_consistent",
            "mc_ttf_blind_*",
            "ho_*",
            "reference_model_residual_ratio",
            *LOOP_CHECKS,
        ),  # fmt: skip
        reason="the HO command matrix the RTC applies: against its factors, blind to the "
        "runner's LGS tip/tilt/focus, its model residual against the runner's MMSE, and "
        "in closed loop",
    ),
)
POLC_STAGE = Stage(
    "polc",
    POLC,
    _polc,
    reads=("wfs", "dms", "loops.ho", "validation.max_sensitivity_peak"),
    inputs=("command_matrix", "interaction"),
    input_datasets={"command_matrix": ("Mc",), "interaction": DM_BLOCKS},
    conditions=("elevation_deg", "pfdm_rotation_deg"),
    description="Pseudo-open-loop matrix H = I − Mc D_DM and the HO loop analysis.",
    estimate=_est_polc,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("polc_h_consistent", "dm_interaction_*", "ho_*", *LOOP_CHECKS),
        reason="the RTC's POLC H and D_DM: H against I − Mc D_DM, D_DM against the runner's "
        "own interaction, and the HO loop closed with both",
    ),
)
DEGRADED_STAGE = Stage(
    "degraded_command_matrix",
    COMMAND_MATRIX,
    _degraded,
    reads=NOISE_READS,
    inputs=("slope_space_matrix", "command_matrix", "ttf_filter", "interaction"),
    input_datasets={
        "command_matrix": ("PiPR",),
        "ttf_filter": ("basis",),
        "interaction": DM_BLOCKS,
    },
    conditions=("elevation_deg", "pfdm_rotation_deg", "lgs_validity"),
    variants=lgs_patterns,
    version=2,
    description="Command matrices (and POLC H) with one or two LGS missing, as exact "
    "updates of the nominal one.",
    variant_estimate=_est_degraded,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("degraded_*",),
        reason="the command matrix (and H) the RTC switches to when those LGS are lost: "
        "every stored pattern against its recorded factors (the exact update of the nominal "
        "PiPR with the slope-space matrix, TTF basis and noise whitening), its H, and the "
        "runner's own model with those LGS missing (zero weight on their WFS, TT/focus "
        "blindness, model residual over the runner's optimum of the pattern); the selected "
        "patterns (validation.degraded_patterns) in closed loop with those WFSs inhibited, "
        "beside the runner's MMSE of the same pattern (runner/degraded_checks.py, "
        "runner/degraded_loop.py)",
    ),
)
# The degraded stage first: the build (inputs first, depth first) then runs
# slope_space_matrix before command_matrix and polc, so that the reconstructor R and the
# layer interaction (5 GiB each at full scale) are released before the command matrices
# are held.
STAGES = (STAGE, PROJECTION_STAGE, DEGRADED_STAGE, COMMAND_STAGE, POLC_STAGE)
