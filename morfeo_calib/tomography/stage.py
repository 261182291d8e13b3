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
* ``slope_space_matrix``: the whitened ``B̂ = W D̃ R W⁻¹ = G N⁻¹ Gᵀ`` [1] over the
  stacked LGS slopes, once per node, stored as its lower WFS-pair blocks ``B/<w>/<v>``
  (``w`` at or after ``v`` in config order; B̂ is symmetric): ``n m (m + p)`` flops
  instead of ``2 m² n``. Every degraded command matrix is an exact Woodbury update from
  it (:mod:`~morfeo_calib.tomography.degraded`): the ``degraded_command_matrix`` stage
  of :mod:`morfeo_calib.projection.stage`, one per LGS validity pattern with one or two
  LGS missing (:func:`lgs_patterns`; seed: the HO loop keeps running, at lower
  performance). No degraded ``R_K`` (nor the ``T`` of the update) is formed or stored:
  nothing consumes it.

The projection, command matrix and POLC stages are in :mod:`morfeo_calib.projection.stage`,
the multirate look-up tables in :mod:`morfeo_calib.multirate.stage`.
"""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np

from morfeo_calib.atmosphere.profile import compress_config_profile
from morfeo_calib.config import derived
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import DatasetSpec, GateCoverage, ProductType
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.degraded import (
    degraded_command_flops,
    slope_space_blocks,
    slope_space_flops,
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


def stacked(
    product: Product, kind: str, rows: list[str], cols: list[str], dtype=None, order="C"
) -> np.ndarray:
    """Stack interaction blocks ``kind/<row>/<col>/modal`` into one matrix; with
    ``dtype``, written block by block into one array of that dtype and ``order``."""
    blocks = [[product.datasets[f"{kind}/{r}/{c}/modal"].data for c in cols] for r in rows]
    if dtype is None:
        return np.block(blocks)
    heights = [b[0].shape[0] for b in blocks]
    widths = [b.shape[1] for b in blocks[0]]
    out = np.empty((sum(heights), sum(widths)), dtype=dtype, order=order)
    i = 0
    for row, h in zip(blocks, heights, strict=True):
        j = 0
        for b, w in zip(row, widths, strict=True):
            out[i : i + h, j : j + w] = b
            j += w
        i += h
    return out


#: What :func:`ttf_from_product` reads of an interaction product.
CENTROIDS = ("wfs/*/centroids",)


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
    # D̃ stacked once, in the configured dtype (Fortran order, so that R comes back
    # C-ordered), TTF-filtered in place; R is then computed in its memory. The layer
    # interaction is released once stacked (at full scale it is 5 GiB, as large as D̃).
    ttf = ttf_from_product(cfg, inter)
    d_f = stacked(inter, "layer", _lgs(cfg), _layers(cfg), dtype=cfg.compute.dtype, order="F")
    del inter
    ctx.release("layer_interaction")
    ttf.apply(d_f, overwrite=True)
    cphi = layer_prior_variances(cfg, bases, z)
    cn = noise_covariance(cfg, "lgs", z)
    r, diag = mmse_reconstructor(d_f, cn, 1.0 / cphi, dtype=cfg.compute.dtype, overwrite_d=True)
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
    """The lower WFS-pair blocks of ``B̂ = G N⁻¹ Gᵀ`` (:func:`slope_space_blocks`)."""
    cfg = ctx.cfg
    # the layer interaction as this stage's own copy (released by the build): each WFS's
    # blocks are dropped once stacked, so that D (5 GiB at full scale) shrinks as B̂ grows
    inter = ctx.inputs["layer_interaction"]
    ctx.release("layer_interaction")
    inter = replace(inter, datasets=dict(inter.datasets))
    rec = ctx.inputs["reconstructor"]
    r = rec.datasets["R"].data
    lgs, layers = _lgs(cfg), _layers(cfg)
    noise = noise_covariance(cfg, "lgs", ctx.zenith_angle_deg)

    def rows(w: int) -> np.ndarray:  # D̃_w = F_w D_w of one WFS, in the dtype of R
        d = stacked(inter, "layer", [lgs[w]], layers, dtype=r.dtype)
        ttf = degraded_ttf(cfg, inter, [lgs[w]])
        for c in layers:
            del inter.datasets[f"layer/{lgs[w]}/{c}/modal"]
        return ttf.apply(d, overwrite=True)

    blocks, flops = slope_space_blocks(rows, r, noise.parts)
    return StageResult(
        {
            f"B/{lgs[w]}/{lgs[v]}": Dataset(b, "1", ("slope", "slope"))
            for (w, v), b in blocks.items()
        },
        {
            "wfs": lgs,
            "n_slopes": lgs_slope_sizes(cfg, inter),
            "nominal_condition_estimate": rec.metadata["condition_estimate"],
            "flops": flops,
        },
    )


def slope_space_from_product(cfg, product: Product) -> dict[tuple[int, int], np.ndarray]:
    """The lower blocks ``{(w, v): B̂_wv}`` (WFS indices, config order) of a
    ``slope_space_matrix`` product."""
    lgs = _lgs(cfg)
    return {
        (w, v): product.datasets[f"B/{lgs[w]}/{lgs[v]}"].data
        for w in range(len(lgs))
        for v in range(w + 1)
    }


def lgs_sizes(cfg):
    """(LGS slopes, layer modes, DM modes, bytes per element) for the cost estimates."""
    slopes = sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs")
    modes = sum(ly.n_modes for ly in cfg.reconstruction)
    dm = sum(d.n_modes for d in cfg.dms)
    item = 4 if cfg.compute.dtype == "float32" else 8
    return slopes, modes, dm, item


def lgs_slope_counts(cfg) -> list[int]:
    """Slopes of each LGS WFS (config order), from the configuration."""
    return [derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs"]


def _est_r(cfg) -> Estimate:
    """The input ``layer_interaction`` and the stacked ``D̃`` while stacking, then (the
    input released) ``D̃`` (which becomes ``G``, then ``R``, in place) and ``N``:
    ``m n + max(m n, n²)``; normal matrix ``n² m`` (lower triangle), Cholesky ``n³/3``,
    solve ``2 n² m``."""
    m, n, _, b = lgs_sizes(cfg)
    memory = b * (m * n + max(m * n, n * n))
    return Estimate(float(memory), float(m * n * n + n**3 / 3 + 2 * n * n * m))


def _est_ttf(cfg) -> Estimate:
    """The LGS centroid blocks held (slopes × 3), the filter's basis ``U`` (slopes × 3 per
    LGS, dense) and the removed signals (its transpose), float64; one 3-column QR per LGS
    and the two dense matrices formed."""
    m = sum(lgs_slope_counts(cfg))
    c = 3 * len(lgs_slope_counts(cfg))
    return Estimate(8.0 * (3 * m + 2 * m * c), 2.0 * m * 9 * 2 + 2.0 * m * c)


def slope_space_memory(cfg) -> float:
    """Peak bytes of :func:`_slope_space`: the input ``R`` throughout; at WFS ``w``, the
    rows of ``D`` not yet used (those of ``w`` dropped once stacked), ``G_w``, one WFS of
    ``R W⁻¹`` and the lower blocks of ``B̂`` done so far — the largest over ``w``."""
    m, n, _, b = lgs_sizes(cfg)
    sizes = lgs_slope_counts(cfg)
    off = np.cumsum([0, *sizes])
    peak, done = 0, 0
    for w, mw in enumerate(sizes):
        stacking = (m - off[w]) * n + mw * n + done
        done += sum(mw * sizes[v] for v in range(w + 1))
        working = (m - off[w + 1]) * n + mw * n + max(sizes) * n + done
        peak = max(peak, stacking, working)
    return float(b * (m * n + peak))


def _est_b(cfg) -> Estimate:
    """:func:`slope_space_memory`; flops of :func:`slope_space_blocks`."""
    _, n, _, _ = lgs_sizes(cfg)
    return Estimate(slope_space_memory(cfg), slope_space_flops(lgs_slope_counts(cfg), n))


def degraded_flops(cfg, present) -> float:
    """Flops of one degraded pattern: the update
    (:func:`~morfeo_calib.tomography.degraded.degraded_command_flops`), the TTF filter of
    the kept slopes (``12 r |K|``) and the POLC ``H = I − Mc_K D_DM,K`` (``2 r² |K|``)."""
    sizes = lgs_slope_counts(cfg)
    _, _, r, _ = lgs_sizes(cfg)
    k = sum(s for s, ok in zip(sizes, present, strict=True) if ok)
    return degraded_command_flops(sizes, r, present) + 12.0 * r * k + 2.0 * r * r * k


def degraded_memory(cfg, present) -> float:
    """Bytes of one degraded pattern: the inputs (lower blocks of ``B̂``, ``Mc`` and
    ``PiPR``, the DM interaction ``D_DM``), ``Ŝ`` and ``Q[:, M] W_M⁻¹`` in float64,
    ``Y``, the degraded ``Mc`` (kept and full width), ``D_DM,K``, and ``H`` with the
    float64 copies of ``Mc_K`` and ``D_DM,K`` it is computed from (a sum over phases
    that do not all overlap: an upper bound)."""
    m, _, r, b = lgs_sizes(cfg)
    sizes = lgs_slope_counts(cfg)
    nm = sum(s for s, ok in zip(sizes, present, strict=True) if not ok)
    k = m - nm
    lower = sum(sizes[w] * sizes[v] for w in range(len(sizes)) for v in range(w + 1))
    inputs = b * (lower + 2 * r * m + m * r)
    work = 8 * (nm * nm + r * nm) + b * (r * nm + r * k + r * m + k * r)
    work += 8 * (2 * k * r + r * r)  # the float64 copies of Mc_K and D_DM,K for H
    return float(inputs + work)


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
    2,
    "Whitened slope-space matrix B̂ = W D̃ R W⁻¹ = G N⁻¹ Gᵀ [1] of the nominal "
    "reconstruction over the stacked LGS slopes (symmetric: its lower WFS-pair blocks), "
    "from which each degraded command matrix is an exact Woodbury update.",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec(
            "B/*/*",
            "1",
            ("slope", "slope"),
            "B̂ block of the row WFS and the column WFS (the row WFS at or after the column "
            "WFS in config order)",
        ),
    ),
)

TTF_STAGE = Stage(
    "ttf_filter",
    TTF_FILTER,
    _ttf,
    reads=("wfs",),
    inputs=("layer_interaction",),
    input_datasets={"layer_interaction": CENTROIDS},
    conditions=("elevation_deg",),
    description="Low-rank LGS tip-tilt-focus slope filter.",
    estimate=_est_ttf,
    gate=GateCoverage(
        ("not_read_by_rtc",),
        reason="a factor only, of the degraded command matrices (F_TTF is inside every Mc)",
    ),
)
RECONSTRUCTOR_STAGE = Stage(
    "reconstructor",
    RECONSTRUCTOR,
    _reconstructor,
    reads=NOISE_READS + PROFILE_READS + ("reconstruction", "compute.dtype"),
    inputs=("layer_interaction", "modal_bases"),
    conditions=("elevation_deg",),
    version=2,
    description="MMSE tomographic reconstructor on TTF-filtered LGS slopes.",
    estimate=_est_r,
    gate=GateCoverage(
        ("not_read_by_rtc",),
        reason="a factor only, of Mc = Π P R F_TTF (read by mc_factors): the RTC applies Mc",
    ),
)
SLOPE_SPACE_STAGE = Stage(
    "slope_space_matrix",
    SLOPE_SPACE_MATRIX,
    _slope_space,
    reads=NOISE_READS,
    inputs=("layer_interaction", "reconstructor"),
    conditions=("elevation_deg",),
    version=2,
    description="Whitened B̂ = G N⁻¹ Gᵀ (lower blocks), from which every degraded "
    "command matrix is an exact update.",
    estimate=_est_b,
    gate=GateCoverage(
        ("not_read_by_rtc",),
        reason="a factor only, of the degraded command matrices (judged themselves)",
    ),
)

STAGES = (
    TTF_STAGE,
    RECONSTRUCTOR_STAGE,
    SLOPE_SPACE_STAGE,
    LO_STAGE,
    REF_STAGE,
)
