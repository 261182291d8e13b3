"""Stages of the HO chain: ``ttf_filter``, ``reconstructor``, ``projection``,
``command_matrix`` and ``polc`` (seed Sec. "Command matrix", Eq. comm_mat, Appendix C).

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
* ``projection``: ``P[dm_mode, layer_mode]`` over the seed Table 4 directions
  (conditions-free: layers and DMs sit at fixed distances along the line of sight).
* ``command_matrix``: ``Mc = Π · P · R · F_TTF`` [m RMS of DM mode per rad]; ``Π`` is the
  identity until a mis-registration estimate exists (issue 8).
* ``polc``: ``H = I − Π P R D_DM`` (DM modes × DM modes; ``D_DM`` of the physical DMs)
  and the steady-state gain check.
* ``degraded_reconstructor`` / ``degraded_command_matrix``: fan-outs over the LGS
  validity patterns with one or two LGS missing (seed: the HO loop keeps running, at
  lower performance); product types ``reconstructor`` / ``command_matrix`` with the extra
  condition ``lgs_validity``, the second reading the first variant by variant. ``Mc``
  keeps the full slope width, with zero columns for the missing WFS; ``H`` is its POLC
  matrix. The MMSE solves depend on the layer interaction only, so a new DM placement
  rebuilds ``Mc`` and ``H`` and keeps every reconstructor.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from morfeo_calib.atmosphere.profile import compress_config_profile
from morfeo_calib.config import derived
from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.projection.command import command_matrix, polc_matrix
from morfeo_calib.projection.fitting import projection_from_config
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.mmse import mmse_reconstructor
from morfeo_calib.tomography.ttf import TTFFilter, lgs_ttf_filter


def _lgs(cfg) -> list[str]:
    return [w.name for w in cfg.wfs if w.kind == "lgs"]


def _layers(cfg) -> list[str]:
    return [f"L{i}" for i in range(len(cfg.reconstruction))]


def _dms(cfg) -> list[str]:
    return [dm.name for dm in cfg.dms]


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


# ----------------------------------------------------------------------- projection


def _pupil_points(cfg) -> tuple[np.ndarray, np.ndarray]:
    """Pupil sample points (n, 2) [m] and their transmission weights."""
    n = cfg.telescope.pupil_samples
    mask = derived.pupil(cfg).mask(n)
    c = (np.arange(n) - 0.5 * (n - 1)) * (cfg.telescope.diameter_m / n)
    xx, yy = np.meshgrid(c, c)
    return np.column_stack([xx[mask], yy[mask]]), np.ones(int(mask.sum()))


def _projection(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    bases = bases_from_product(ctx.inputs["modal_bases"])
    planes = plane_models(cfg)
    pts, w = _pupil_points(cfg)

    def maps(theta_x: float, theta_y: float):
        def block(names):
            cols = []
            for name in names:
                pm = planes[name]
                shifted = pts + np.array([theta_x, theta_y]) * pm.distance_m
                f = influence_matrix(pm.positions, pm.influence, shifted)
                cols.append(np.asarray(f @ bases[name].m2c))
            return np.hstack(cols)

        return block(_layers(cfg)), block(_dms(cfg))

    proj = projection_from_config(cfg, maps, pixel_weights=w)
    return StageResult(
        {"P": Dataset(proj.p, "m/m", ("dm_mode", "layer_mode"))},
        {
            "lambda_max": proj.lambda_max,
            "tikhonov": proj.tikhonov,
            "directions": int(len(derived.projection_directions(cfg)[1])),
        },
    )


# ----------------------------------------------------------------------- command matrix


def pi_block(cfg, product: Product) -> np.ndarray | None:
    """Block-diagonal ``Π_misreg`` over the DMs (``None`` when every block is identity)."""
    import scipy.linalg as sla

    if all(product.metadata["dms"][d]["identity"] for d in _dms(cfg)):
        return None
    return sla.block_diag(*[product.datasets[f"{d}/Pi"].data for d in _dms(cfg)])


def _command(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    r = ctx.input_array("reconstructor", "R")
    p = ctx.input_array("projection", "P")
    ttf = ttf_from_product(cfg, ctx.inputs["layer_interaction"])
    pi = pi_block(cfg, ctx.inputs["virtual_to_physical"])
    mc = command_matrix(r, p=p, pi=pi, ttf=ttf)
    return StageResult(
        {"Mc": Dataset(np.ascontiguousarray(mc), "m/rad", ("dm_mode", "slope"))},
        {
            "factors": ["Pi_misreg" if pi is not None else "Pi_misreg = I", "P", "R", "F_TTF"],
            "wfs": _lgs(cfg),
            "dms": _dms(cfg),
        },
    )


def _polc(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    r = ctx.input_array("reconstructor", "R")
    p = ctx.input_array("projection", "P")
    d_dm = stacked(ctx.inputs["interaction"], "dm", _lgs(cfg), _dms(cfg))
    pi = pi_block(cfg, ctx.inputs["virtual_to_physical"])
    h = polc_matrix(p if pi is None else pi @ p, r, d_dm)
    ev = np.linalg.eigvals(np.eye(h.shape[0]) - h)  # eigenvalues of P R D_DM
    return StageResult(
        {
            "H": Dataset(h, "1", ("dm_mode", "dm_mode")),
            "D_DM": Dataset(d_dm, "rad/m", ("slope", "dm_mode")),
        },
        {
            "prd_eigenvalue_max_abs": float(np.max(np.abs(ev))),
            "prd_eigenvalue_min_real": float(np.min(ev.real)),
        },
    )


def _lgs_patterns(cfg) -> list[dict]:
    import itertools

    n = len(_lgs(cfg))
    out = []
    for k in (1, 2):
        for missing in itertools.combinations(range(n), k):
            out.append({"lgs_validity": [i not in missing for i in range(n)]})
    return out


def _valid_lgs(cfg, ctx: StageContext) -> list[str]:
    valid = [bool(v) for v in ctx.conditions["lgs_validity"]]
    return [w for w, v in zip(_lgs(cfg), valid, strict=True) if v]


def _degraded_ttf(cfg, inter: Product, keep: list[str]) -> TTFFilter:
    return lgs_ttf_filter(cfg, [inter.datasets[f"wfs/{w}/centroids"].data for w in keep])


def _degraded_reconstructor(ctx: StageContext) -> StageResult:
    """R of the valid LGS only (their slopes stacked, TTF-filtered), per validity pattern."""
    from morfeo_calib.sensors.noise import StackedNoise, wfs_slope_noise

    cfg = ctx.cfg
    z = ctx.zenith_angle_deg
    keep = _valid_lgs(cfg, ctx)
    inter = ctx.inputs["layer_interaction"]
    bases = bases_from_product(ctx.inputs["modal_bases"])
    d = stacked(inter, "layer", keep, _layers(cfg)).astype(np.float64)
    ttf = _degraded_ttf(cfg, inter, keep)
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


def _degraded(ctx: StageContext) -> StageResult:
    """Mc (full slope width, zero columns for the missing LGS) and H of one pattern."""
    cfg = ctx.cfg
    keep = _valid_lgs(cfg, ctx)
    lgs = _lgs(cfg)
    layers = ctx.inputs["layer_interaction"]
    r = ctx.input_array("degraded_reconstructor", "R")
    ttf = _degraded_ttf(cfg, layers, keep)
    p = ctx.input_array("projection", "P")
    pi = pi_block(cfg, ctx.inputs["virtual_to_physical"])
    pp = p if pi is None else pi @ p
    mc_valid = command_matrix(r, p=pp, ttf=ttf)
    h = polc_matrix(pp, r, stacked(ctx.inputs["interaction"], "dm", keep, _dms(cfg)))
    sizes = [layers.metadata["wfs"][w]["n_slopes"] for w in lgs]
    mc = np.zeros((mc_valid.shape[0], sum(sizes)), dtype=mc_valid.dtype)
    col = src = 0
    for w, n in zip(lgs, sizes, strict=True):
        if w in keep:
            mc[:, col : col + n] = mc_valid[:, src : src + n]
            src += n
        col += n
    rec = ctx.inputs["degraded_reconstructor"].metadata
    return StageResult(
        {
            "Mc": Dataset(mc, "m/rad", ("dm_mode", "slope")),
            "H": Dataset(h, "1", ("dm_mode", "dm_mode")),
        },
        {
            "missing": [w for w in lgs if w not in keep],
            "diagnostics": rec["diagnostics"],
            "condition_estimate": rec["condition_estimate"],
        },
    )


def _size(cfg):
    slopes = sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs")
    modes = sum(ly.n_modes for ly in cfg.reconstruction)
    dm = sum(d.n_modes for d in cfg.dms)
    item = 4 if cfg.compute.dtype == "float32" else 8
    return slopes, modes, dm, item


def _est_r(cfg) -> Estimate:
    m, n, _, b = _size(cfg)
    return Estimate(float(b * (2 * m * n + n * n)), float(m * n * n + n**3 / 3 + 2 * n * n * m))


def _est_mc(cfg) -> Estimate:
    m, n, k, b = _size(cfg)
    return Estimate(float(b * (m * n + k * n + k * m)), float(2 * k * n * m))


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

TTF_STAGE = Stage(
    "ttf_filter",
    "ttf_filter",
    _ttf,
    reads=("wfs",),
    inputs=("layer_interaction",),
    conditions=("elevation_deg",),
    description="Low-rank LGS tip-tilt-focus slope filter.",
)
RECONSTRUCTOR_STAGE = Stage(
    "reconstructor",
    "reconstructor",
    _reconstructor,
    reads=NOISE_READS + PROFILE_READS + ("reconstruction", "compute.dtype"),
    inputs=("layer_interaction", "modal_bases"),
    conditions=("elevation_deg",),
    description="MMSE tomographic reconstructor on TTF-filtered LGS slopes.",
    estimate=_est_r,
)
PROJECTION_STAGE = Stage(
    "projection",
    "projection",
    _projection,
    reads=("telescope", "projection"),
    inputs=("modal_bases",),
    description="Projection of layer modes onto DM modes (Table 4).",
)
COMMAND_STAGE = Stage(
    "command_matrix",
    "command_matrix",
    _command,
    reads=("wfs",),
    inputs=("reconstructor", "projection", "layer_interaction", "virtual_to_physical"),
    conditions=("elevation_deg", "pfdm_rotation_deg"),
    description="Mc = Π · P · R · F_TTF.",
    estimate=_est_mc,
)
POLC_STAGE = Stage(
    "polc",
    "polc",
    _polc,
    reads=("wfs", "dms"),
    inputs=("reconstructor", "projection", "interaction", "virtual_to_physical"),
    conditions=("elevation_deg", "pfdm_rotation_deg"),
    description="Pseudo-open-loop matrix H = I − P R D_DM.",
)
DEGRADED_RECONSTRUCTOR_STAGE = Stage(
    "degraded_reconstructor",
    "reconstructor",
    _degraded_reconstructor,
    reads=NOISE_READS + PROFILE_READS + ("reconstruction", "compute.dtype"),
    inputs=("layer_interaction", "modal_bases"),
    conditions=("elevation_deg", "lgs_validity"),
    variants=_lgs_patterns,
    description="MMSE reconstructors with one or two LGS missing.",
    estimate=_est_r,
)
DEGRADED_STAGE = Stage(
    "degraded_command_matrix",
    "command_matrix",
    _degraded,
    reads=("wfs",),
    inputs=(
        "degraded_reconstructor",
        "layer_interaction",
        "interaction",
        "projection",
        "virtual_to_physical",
    ),
    conditions=("elevation_deg", "pfdm_rotation_deg", "lgs_validity"),
    variants=_lgs_patterns,
    description="Command matrices (and POLC H) with one or two LGS missing.",
    estimate=_est_mc,
)
STAGES = (
    TTF_STAGE,
    RECONSTRUCTOR_STAGE,
    PROJECTION_STAGE,
    COMMAND_STAGE,
    POLC_STAGE,
    DEGRADED_RECONSTRUCTOR_STAGE,
    DEGRADED_STAGE,
)
