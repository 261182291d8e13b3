"""Stages of the tomography: ``ttf_filter``, ``reconstructor``,
``degraded_reconstructor`` (seed Sec. "Command matrix", Eq. comm_mat, Appendix C) and,
from :mod:`~morfeo_calib.tomography.ngs_stage`, the NGS-loop reconstructors
``lo_reconstructor`` and ``ref_reconstructor``.

* ``ttf_filter``: ``F_TTF = I − U Uᵀ`` over the stacked LGS slopes; dataset ``basis``
  (= U, slope × component, 3 components per LGS WFS) and ``signals`` ((AᵀA)⁻¹Aᵀ: slopes →
  removed tip [rad], tilt [rad] and focus curvature [rad/m] of each LGS, for the jitter
  mirrors and focus stages); signatures from the centroids of the lit subaperture parts
  stored in the interaction product.
* ``reconstructor``: ``R = (D̃ᵀ Cn⁻¹ D̃ + Cφ⁻¹)⁻¹ D̃ᵀ Cn⁻¹`` [m RMS per rad] with
  ``D̃ = F_TTF D`` (split tomography: the layers are reconstructed from TT- and
  focus-filtered LGS slopes). ``Cφ`` is diagonal in the KL bases: each layer's KL
  variances (whole profile at zenith) × its compressed Cn² fraction at this elevation ×
  airmass. ``Cn`` is the elongation-aware LGS noise covariance.
* ``slope_space_matrix``: ``B = D̃ R`` [rad/rad] over the stacked LGS slopes, once per
  node (``2 m² n`` flops).
* ``degraded_reconstructor``: a fan-out over the LGS validity patterns with one or two
  LGS missing (seed: the HO loop keeps running, at lower performance), with the extra
  condition ``lgs_validity``: the exact Woodbury update ``T = (I − B_MM)⁻¹ B_MK`` of the
  nominal reconstructor (:mod:`~morfeo_calib.tomography.degraded`), not a new MMSE solve
  — ``R_K = R[:, K] + R[:, M] T`` equals the direct solve for the valid LGS to rounding.
  Its command matrices are the ``degraded_command_matrix`` stage of
  :mod:`morfeo_calib.projection.stage`, which applies ``T`` to the nominal ``Π P R``
  variant by variant (same :func:`lgs_patterns`).

The projection, command matrix and POLC stages are in :mod:`morfeo_calib.projection.stage`,
the multirate look-up tables in :mod:`morfeo_calib.multirate.stage`.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from morfeo_calib.atmosphere.profile import compress_config_profile
from morfeo_calib.config import derived
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import DatasetSpec, ProductType
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.degraded import (
    PatternUpdate,
    pattern_update,
    slope_index,
    slope_space_flops,
    slope_space_matrix,
    update_condition_bound,
    update_flops,
)
from morfeo_calib.tomography.mmse import mmse_reconstructor
from morfeo_calib.tomography.ngs_stage import LO_STAGE, REF_STAGE
from morfeo_calib.tomography.ttf import TTFFilter, lgs_ttf_filter


def lgs_names(cfg) -> list[str]:
    """Names of the LGS WFS, config order."""
    return [w.name for w in cfg.wfs if w.kind == "lgs"]


def layer_names(cfg) -> list[str]:
    """Names of the reconstruction layers (``L0``, ``L1`` …)."""
    return [f"L{i}" for i in range(len(cfg.reconstruction))]


_lgs = lgs_names
_layers = layer_names


def stacked(product: Product, kind: str, rows: list[str], cols: list[str]) -> np.ndarray:
    """Stack interaction blocks ``kind/<row>/<col>/modal`` into one matrix."""
    return np.block([[product.datasets[f"{kind}/{r}/{c}/modal"].data for c in cols] for r in rows])


def ttf_from_product(cfg, interaction: Product) -> TTFFilter:
    return lgs_ttf_filter(cfg, [interaction.datasets[f"wfs/{w}/centroids"].data for w in _lgs(cfg)])


# ----------------------------------------------------------------------- ttf_filter


def _ttf(ctx: StageContext) -> StageResult:
    f = ttf_from_product(ctx.cfg, ctx.inputs["layer_interaction"])
    return StageResult(
        {
            "basis": Dataset(f.basis(), "1", ("slope", "component")),
            # The removed signals drive the jitter mirrors and the LGS focus stages.
            "signals": Dataset(f.removed_matrix(), "rad|rad/m", ("component", "slope")),
        },
        {"wfs": _lgs(ctx.cfg), "components": ["tip", "tilt", "focus"]},
    )


# ----------------------------------------------------------------------- reconstructor


def layer_prior_variances(cfg, bases: dict, zenith_angle_deg: float) -> np.ndarray:
    """Diagonal of ``Cφ`` [m²] over the stacked layer modes at this zenith angle."""
    prof = compress_config_profile(cfg, zenith_angle_deg)
    x = derived.airmass(cfg, zenith_angle_deg)
    parts = []
    for i, name in enumerate(_layers(cfg)):
        var = bases[name].variances
        if var is None:
            raise ValueError(f"layer {name} has no KL variances: its basis must be KL")
        parts.append(var * prof.fractions[i] * x)
    return np.concatenate(parts)


def _reconstructor(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    z = ctx.zenith_angle_deg
    inter = ctx.inputs["layer_interaction"]
    bases = bases_from_product(ctx.inputs["modal_bases"])
    d = stacked(inter, "layer", _lgs(cfg), _layers(cfg)).astype(np.float64)
    ttf = ttf_from_product(cfg, inter)
    d_f = ttf.apply(d)
    cphi = layer_prior_variances(cfg, bases, z)
    cn = noise_covariance(cfg, "lgs", z)
    r, diag = mmse_reconstructor(d_f, cn, 1.0 / cphi, dtype=cfg.compute.dtype)
    return StageResult(
        {
            "R": Dataset(np.ascontiguousarray(r), "m/rad", ("layer_mode", "slope")),
            "prior_variance": Dataset(cphi, "m^2", ("layer_mode",)),
        },
        {"diagnostics": asdict(diag), "condition_estimate": diag.condition_estimate},
    )


def lgs_patterns(cfg) -> list[dict]:
    """The degraded LGS validity patterns: one or two LGS missing (``lgs_validity``)."""
    import itertools

    n = len(_lgs(cfg))
    out = []
    for k in (1, 2):
        for missing in itertools.combinations(range(n), k):
            out.append({"lgs_validity": [i not in missing for i in range(n)]})
    return out


def valid_lgs(cfg, ctx: StageContext) -> list[str]:
    """The LGS WFS valid in this node's ``lgs_validity`` pattern."""
    valid = [bool(v) for v in ctx.conditions["lgs_validity"]]
    return [w for w, v in zip(_lgs(cfg), valid, strict=True) if v]


def degraded_ttf(cfg, inter: Product, keep: list[str]) -> TTFFilter:
    """The TTF filter over the slopes of the LGS ``keep`` only."""
    return lgs_ttf_filter(cfg, [inter.datasets[f"wfs/{w}/centroids"].data for w in keep])


def lgs_slope_sizes(cfg, inter: Product) -> list[int]:
    """Slopes of each LGS WFS in the stacked vector, config order."""
    return [int(inter.metadata["wfs"][w]["n_slopes"]) for w in _lgs(cfg)]


def _slope_space(ctx: StageContext) -> StageResult:
    """``B = D̃ R`` over the stacked LGS slopes (:mod:`~morfeo_calib.tomography.degraded`)."""
    cfg = ctx.cfg
    inter = ctx.inputs["layer_interaction"]
    rec = ctx.inputs["reconstructor"]
    d = stacked(inter, "layer", _lgs(cfg), _layers(cfg)).astype(np.float64)
    d_f = ttf_from_product(cfg, inter).apply(d, overwrite=True)
    b = slope_space_matrix(d_f, rec.datasets["R"].data)
    return StageResult(
        {"B": Dataset(b, "rad/rad", ("slope", "slope"))},
        {
            "wfs": _lgs(cfg),
            "n_slopes": lgs_slope_sizes(cfg, inter),
            "nominal_condition_estimate": rec.metadata["condition_estimate"],
        },
    )


def _degraded_reconstructor(ctx: StageContext) -> StageResult:
    """The Woodbury update ``T`` of one validity pattern: ``R_K = R[:, K] + R[:, M] T``.

    Exact for the MMSE reconstructor of the valid LGS only (their slopes stacked and
    TTF-filtered, their own noise): losing a WFS removes whole rows of the measurement
    model (:mod:`~morfeo_calib.tomography.degraded`). The degraded ``R_K`` itself is
    never formed; ``degraded_command_matrix`` applies ``T`` to the nominal ``Π P R``.
    """
    cfg = ctx.cfg
    keep = valid_lgs(cfg, ctx)
    space = ctx.inputs["slope_space_matrix"]
    b = space.datasets["B"].data
    kept, missing = slope_index(space.metadata["n_slopes"], ctx.conditions["lgs_validity"])
    up = pattern_update(b, kept, missing)
    bound = update_condition_bound(space.metadata["nominal_condition_estimate"], up)
    return StageResult(
        {
            "T": Dataset(up.t.astype(b.dtype), "1", ("missing_slope", "kept_slope")),
            "kept": Dataset(kept.astype(np.int64), "1", ("kept_slope",)),
            "missing": Dataset(missing.astype(np.int64), "1", ("missing_slope",)),
        },
        {
            "wfs": keep,
            "missing": [w for w in _lgs(cfg) if w not in keep],
            "lambda_min": up.lambda_min,
            # an upper bound on κ(N_K): κ(N) / λ_min(I − B_MM)
            "condition_estimate": bound,
            "method": "woodbury update of the nominal reconstructor",
        },
    )


def update_from_product(product: Product):
    """The :class:`~morfeo_calib.tomography.degraded.PatternUpdate` of a
    ``degraded_reconstructor`` product."""
    return PatternUpdate(
        product.datasets["kept"].data,
        product.datasets["missing"].data,
        np.asarray(product.datasets["T"].data),
        float(product.metadata["lambda_min"]),
    )


def lgs_sizes(cfg):
    """(LGS slopes, layer modes, DM modes, bytes per element) for the cost estimates."""
    slopes = sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs")
    modes = sum(ly.n_modes for ly in cfg.reconstruction)
    dm = sum(d.n_modes for d in cfg.dms)
    item = 4 if cfg.compute.dtype == "float32" else 8
    return slopes, modes, dm, item


def _est_r(cfg) -> Estimate:
    m, n, _, b = lgs_sizes(cfg)
    return Estimate(float(b * (2 * m * n + n * n)), float(m * n * n + n**3 / 3 + 2 * n * n * m))


def _est_b(cfg) -> Estimate:
    m, n, _, b = lgs_sizes(cfg)
    return Estimate(float(b * (2 * m * n + m * m)), slope_space_flops(m, n))


def _largest_missing(cfg) -> tuple[int, int]:
    """(slopes, LGS WFS) of the worst pattern: the two largest LGS missing."""
    sizes = sorted((derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs"), reverse=True)
    return sum(sizes[:2]), len(sizes)


def _est_update(cfg) -> Estimate:
    m, n, r, b = lgs_sizes(cfg)
    mm, _ = _largest_missing(cfg)
    f = update_flops(m, n, r, mm)
    # B (read), the float64 |M|² LU and |M|×|K| right-hand side
    return Estimate(float(b * m * m + 8 * (mm * mm + 2 * mm * (m - mm))), f["lu"] + f["solve"])


NOISE_READS = (
    "telescope",
    "lgs",
    "wfs",
    "atmosphere.seeing_arcsec",
    "atmosphere.r0_m",
    "atmosphere.reference_wavelength_nm",
)
PROFILE_READS = (
    "atmosphere.heights_m",
    "atmosphere.cn2_fractions",
    "atmosphere.wind_speed_m_s",
    "atmosphere.wind_direction_deg",
)

TTF_FILTER = ProductType(
    "ttf_filter",
    1,
    "Tip-tilt-focus filter of LGS slopes, stored as its low-rank projector (never the "
    "dense identity-minus-projector).",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("basis", "1", ("slope", "component"), "U: F_TTF = I - U U^T"),
        DatasetSpec(
            "signals",
            "rad|rad/m",
            ("component", "slope"),
            "(A^T A)^-1 A^T: slopes -> removed tip, tilt [rad] and focus [rad/m] per LGS",
        ),
    ),
)
RECONSTRUCTOR = ProductType(
    "reconstructor",
    1,
    "Tomographic MMSE reconstructor R[mode, slope] from LGS slopes to layer modes [m/rad].",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("R", "m/rad", ("layer_mode", "slope"), "MMSE reconstructor"),
        DatasetSpec("prior_variance", "m^2", ("layer_mode",), "diagonal of C_phi"),
    ),
)

SLOPE_SPACE_MATRIX = ProductType(
    "slope_space_matrix",
    1,
    "B = D̃ R [rad/rad]: the nominal reconstruction's slope-space matrix over the stacked "
    "LGS slopes, from which each degraded reconstructor is an exact Woodbury update.",
    required_conditions=("elevation_deg",),
    datasets=(DatasetSpec("B", "rad/rad", ("slope", "slope"), "B = F_TTF D R"),),
)
DEGRADED_RECONSTRUCTOR = ProductType(
    "degraded_reconstructor",
    1,
    "Woodbury update of the MMSE reconstructor for one LGS validity pattern: "
    "R_K = R[:, kept] + R[:, missing] T, T = (I - B_MM)^-1 B_MK.",
    required_conditions=("elevation_deg", "lgs_validity"),
    datasets=(
        DatasetSpec("T", "1", ("missing_slope", "kept_slope"), "(I - B_MM)^-1 B_MK"),
        DatasetSpec("kept", "1", ("kept_slope",), "stacked-slope indices of the valid LGS"),
        DatasetSpec("missing", "1", ("missing_slope",), "stacked-slope indices of the lost LGS"),
    ),
)

TTF_STAGE = Stage(
    "ttf_filter",
    TTF_FILTER,
    _ttf,
    reads=("wfs",),
    inputs=("layer_interaction",),
    conditions=("elevation_deg",),
    description="Low-rank LGS tip-tilt-focus slope filter.",
)
RECONSTRUCTOR_STAGE = Stage(
    "reconstructor",
    RECONSTRUCTOR,
    _reconstructor,
    reads=NOISE_READS + PROFILE_READS + ("reconstruction", "compute.dtype"),
    inputs=("layer_interaction", "modal_bases"),
    conditions=("elevation_deg",),
    description="MMSE tomographic reconstructor on TTF-filtered LGS slopes.",
    estimate=_est_r,
)
SLOPE_SPACE_STAGE = Stage(
    "slope_space_matrix",
    SLOPE_SPACE_MATRIX,
    _slope_space,
    reads=("wfs",),
    inputs=("layer_interaction", "reconstructor"),
    conditions=("elevation_deg",),
    description="B = D̃ R, from which every degraded reconstructor is an exact update.",
    estimate=_est_b,
)
DEGRADED_RECONSTRUCTOR_STAGE = Stage(
    "degraded_reconstructor",
    DEGRADED_RECONSTRUCTOR,
    _degraded_reconstructor,
    reads=("wfs",),
    inputs=("slope_space_matrix",),
    conditions=("elevation_deg", "lgs_validity"),
    variants=lgs_patterns,
    description="Woodbury updates of the MMSE reconstructor with one or two LGS missing.",
    estimate=_est_update,
)

STAGES = (
    TTF_STAGE,
    RECONSTRUCTOR_STAGE,
    SLOPE_SPACE_STAGE,
    DEGRADED_RECONSTRUCTOR_STAGE,
    LO_STAGE,
    REF_STAGE,
)
