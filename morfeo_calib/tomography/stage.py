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
* ``degraded_reconstructor``: a fan-out over the LGS validity patterns with one or two
  LGS missing (seed: the HO loop keeps running, at lower performance); product type
  ``reconstructor`` with the extra condition ``lgs_validity``. Its command matrices are
  the ``degraded_command_matrix`` stage of :mod:`morfeo_calib.projection.stage`, which
  reads it variant by variant (same :func:`lgs_patterns`).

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


def _degraded_reconstructor(ctx: StageContext) -> StageResult:
    """R of the valid LGS only (their slopes stacked, TTF-filtered), per validity pattern."""
    from morfeo_calib.sensors.noise import StackedNoise, wfs_slope_noise

    cfg = ctx.cfg
    z = ctx.zenith_angle_deg
    keep = valid_lgs(cfg, ctx)
    inter = ctx.inputs["layer_interaction"]
    bases = bases_from_product(ctx.inputs["modal_bases"])
    d = stacked(inter, "layer", keep, _layers(cfg)).astype(np.float64)
    ttf = degraded_ttf(cfg, inter, keep)
    sensors = {w.name: w for w in cfg.wfs}
    cn = StackedNoise([wfs_slope_noise(cfg, sensors[w], z) for w in keep])
    cphi = layer_prior_variances(cfg, bases, z)
    r, diag = mmse_reconstructor(ttf.apply(d), cn, 1.0 / cphi, dtype=cfg.compute.dtype)
    return StageResult(
        {
            "R": Dataset(np.ascontiguousarray(r), "m/rad", ("layer_mode", "slope")),
            "prior_variance": Dataset(cphi, "m^2", ("layer_mode",)),
        },
        {
            "wfs": keep,
            "missing": [w for w in _lgs(cfg) if w not in keep],
            "diagnostics": asdict(diag),
            "condition_estimate": diag.condition_estimate,
        },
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
DEGRADED_RECONSTRUCTOR_STAGE = Stage(
    "degraded_reconstructor",
    RECONSTRUCTOR,
    _degraded_reconstructor,
    reads=NOISE_READS + PROFILE_READS + ("reconstruction", "compute.dtype"),
    inputs=("layer_interaction", "modal_bases"),
    conditions=("elevation_deg", "lgs_validity"),
    variants=lgs_patterns,
    description="MMSE reconstructors with one or two LGS missing.",
    estimate=_est_r,
)

STAGES = (TTF_STAGE, RECONSTRUCTOR_STAGE, DEGRADED_RECONSTRUCTOR_STAGE, LO_STAGE, REF_STAGE)
