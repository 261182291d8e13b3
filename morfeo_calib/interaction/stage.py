"""Stages ``interaction`` (WFS → DM) and ``layer_interaction`` (WFS → layer), per elevation.

They are two products so that a change of DM placement (``dms[i].misregistration`` or a
SPRINT estimate) rebuilds the DM blocks and what uses them, and leaves the layer blocks
and the tomographic reconstructors built from them cached.

``interaction`` (units: slopes in rad, commands in m, modes in m RMS):

* ``dm/<wfs>/<dm>/modal`` — ``D_DM[slope, mode]`` [rad/m] (the DM's controlled modes);
* ``dm/<wfs>/<dm>/zonal/{data,indices,indptr,shape}`` — the zonal block (CSR) [rad/m];
* ``sensitivity/<wfs>/<dm>/<parameter>/{data,indices,indptr,shape}`` — ∂D_zonal/∂p for
  each mis-registration parameter (central differences of the closed-form model), for
  the SPRINT estimation; LGS WFS only (the sensors SPRINT runs on).

``layer_interaction``:

* ``layer/<wfs>/<layer>/modal`` — ``D[slope, mode]`` [rad/m] on the layer's modes.

Both hold, for their planes, ``geometry/<wfs>/<plane>/affine`` — lenslet frame → plane
frame ``[A | b]`` (2, 3) [1 | m] and ``geometry/<wfs>/<plane>/footprint`` — centre x, y and
diameter [m]; and, for every WFS, ``wfs/<wfs>/valid`` (valid-subaperture map),
``wfs/<wfs>/centres`` and ``wfs/<wfs>/centroids`` (of the illuminated part) [m, lenslet
frame], ``wfs/<wfs>/fully_lit``.

DM blocks include the DM's configured mis-registration (``dms[i].misregistration``) and,
for a post-focal DM, the node's ``pfdm_rotation_deg`` (:mod:`morfeo_calib.schedule.conditions`):
they model the physical DMs; layers are virtual and do not depend on it. Blocks are
independent and run through ``ctx.map`` (dask). Slopes are in the lenslet frame (x then y
over valid subapertures in row-major order).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from morfeo_calib.interaction.blocks import (
    interaction_block,
    misregistration_sensitivities,
    wfs_geometry,
)
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import DatasetSpec, GateCoverage, ProductType

WFS_READS = (
    "telescope",
    "lgs.radius_arcsec",
    "lgs.position_angles_deg",
    "lgs.sodium_altitude_m",
    "ngs",
    "wfs",
    "compute.dtype",
)
READS = (*WFS_READS, "dms", "schedule.post_focal_dms")
LAYER_READS = (*WFS_READS, "reconstruction")


def _csr(prefix: str, m: sparse.csr_matrix, units: str, out: dict[str, Dataset]) -> None:
    m = m.tocsr()
    out[f"{prefix}/data"] = Dataset(m.data, units, ("nonzero",))
    out[f"{prefix}/indices"] = Dataset(m.indices.astype(np.int64), "1", ("nonzero",))
    out[f"{prefix}/indptr"] = Dataset(m.indptr.astype(np.int64), "1", ("row_pointer",))
    out[f"{prefix}/shape"] = Dataset(np.asarray(m.shape, dtype=np.int64), "1", ("axis",))


def read_csr(product: Product, prefix: str) -> sparse.csr_matrix:
    """A CSR matrix stored by this stage under ``prefix``."""
    d = product.datasets
    shape = tuple(int(x) for x in d[f"{prefix}/shape"].data)
    return sparse.csr_matrix(
        (d[f"{prefix}/data"].data, d[f"{prefix}/indices"].data, d[f"{prefix}/indptr"].data),
        shape=shape,
    )


def compute(ctx: StageContext) -> StageResult:
    """The ``interaction`` product: every (WFS, DM) block and the LGS sensitivities."""
    return _compute(ctx, "dm")


def compute_layers(ctx: StageContext) -> StageResult:
    """The ``layer_interaction`` product: every (WFS, layer) block."""
    return _compute(ctx, "layer")


def _compute(ctx: StageContext, kind_wanted: str) -> StageResult:
    cfg = ctx.cfg
    z = ctx.zenith_angle_deg
    planes = {n: p for n, p in plane_models(cfg).items() if p.kind == kind_wanted}
    bases = bases_from_product(ctx.inputs["modal_bases"])
    names = [w.name for w in cfg.wfs]
    geoms = dict(zip(names, ctx.map(lambda n: wfs_geometry(cfg, n, z), names), strict=True))
    kinds = {w.name: w.kind for w in cfg.wfs}
    pairs = [(w, p) for w in names for p in planes]
    done = [0]

    from morfeo_calib.schedule.conditions import dm_placement

    # the physical DMs' placement (None: nominal); layers are virtual and do not read it
    mis: dict[str, Misregistration | None] = {}
    if kind_wanted == "dm":
        for dm in cfg.dms:
            placement = dm_placement(cfg, dm, ctx.conditions)
            mis[dm.name] = None if placement.is_identity else placement

    def one(pair):
        w, p = pair
        m = mis.get(p)  # the physical DM as the WFS sees it; layers are virtual
        blk = interaction_block(cfg, geoms[w], planes[p], misregistration=m, m2c=bases[p].m2c)
        sens = None
        if planes[p].kind == "dm" and kinds[w] == "lgs":
            sens = misregistration_sensitivities(cfg, geoms[w], planes[p], misregistration=m)
        done[0] += 1
        ctx.progress(done[0], len(pairs))
        return blk, sens

    results = ctx.map(one, pairs)
    out: dict[str, Dataset] = {}
    for w, g in geoms.items():
        out[f"wfs/{w}/valid"] = Dataset(g.valid.copy(), "1", ("row", "column"))
        out[f"wfs/{w}/centres"] = Dataset(g.segments.centres, "m", ("subaperture", "xy"))
        out[f"wfs/{w}/centroids"] = Dataset(g.segments.centroid, "m", ("subaperture", "xy"))
        out[f"wfs/{w}/fully_lit"] = Dataset(g.segments.fully_lit, "1", ("subaperture",))
    for (w, p), (blk, sens) in zip(pairs, results, strict=True):
        kind = blk.kind
        out[f"{kind}/{w}/{p}/modal"] = Dataset(blk.modal, "rad/m", ("slope", "mode"))
        if kind == "dm":
            _csr(f"dm/{w}/{p}/zonal", blk.zonal, "rad/m", out)
            for name, m in (sens or {}).items():
                _csr(f"sensitivity/{w}/{p}/{name}", m, "rad/m per unit", out)
        a = np.column_stack([np.asarray(blk.plane_map.matrix), blk.plane_map.offset])
        out[f"geometry/{w}/{p}/affine"] = Dataset(a, "1|m", ("row", "column"))
        fp = blk.footprint
        out[f"geometry/{w}/{p}/footprint"] = Dataset(
            np.array([fp.x, fp.y, fp.diameter]), "m", ("x_y_diameter",)
        )
    meta = {
        "zenith_angle_deg": z,
        "slope_frame": "lenslet",
        "wfs": {w: {"n_slopes": g.n_slopes, "source": g.source.name} for w, g in geoms.items()},
        "planes": {
            p: {"kind": pm.kind, "n_modes": int(bases[p].m2c.shape[1])} for p, pm in planes.items()
        },
    }
    return StageResult(out, meta)


def _estimate(cfg, modes: int) -> Estimate:
    from morfeo_calib.config import derived

    slopes = sum(derived.n_slopes(cfg, w) for w in cfg.wfs)
    item = 4 if cfg.compute.dtype == "float32" else 8
    return Estimate(memory_bytes=float(slopes * modes * item), flops=float(2 * slopes * modes * 50))


def _csr_specs(prefix: str, units: str, what: str, required: bool) -> tuple[DatasetSpec, ...]:
    return (
        DatasetSpec(f"{prefix}/data", units, ("nonzero",), f"{what} (CSR values)", required),
        DatasetSpec(f"{prefix}/indices", "1", ("nonzero",), "CSR column indices", required),
        DatasetSpec(f"{prefix}/indptr", "1", ("row_pointer",), "CSR row pointers", required),
        DatasetSpec(f"{prefix}/shape", "1", ("axis",), "CSR shape", required),
    )


#: Datasets both interaction products hold for their planes and every WFS.
_GEOMETRY_SPECS = (
    DatasetSpec("geometry/*/*/affine", "1|m", ("row", "column"), "lenslet -> plane [A | b]"),
    DatasetSpec("geometry/*/*/footprint", "m", ("x_y_diameter",), "footprint on the plane"),
    DatasetSpec("wfs/*/valid", "1", ("row", "column"), "valid-subaperture map"),
    DatasetSpec("wfs/*/centres", "m", ("subaperture", "xy"), "subaperture centres"),
    DatasetSpec("wfs/*/centroids", "m", ("subaperture", "xy"), "centroids of the lit parts"),
    DatasetSpec("wfs/*/fully_lit", "1", ("subaperture",), "fully illuminated subapertures"),
)

INTERACTION = ProductType(
    "interaction",
    1,
    "Synthetic interaction matrices D_DM[slope, mode] per (WFS, DM) block [rad/m], zonal "
    "blocks and the LGS mis-registration sensitivities.",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("dm/*/*/modal", "rad/m", ("slope", "mode"), "D_DM on the DM's modes"),
        *_csr_specs("dm/*/*/zonal", "rad/m", "zonal block", True),
        *_csr_specs("sensitivity/*/*/*", "rad/m per unit", "dD_zonal/dp (LGS only)", False),
        *_GEOMETRY_SPECS,
    ),
)
LAYER_INTERACTION = ProductType(
    "layer_interaction",
    1,
    "Synthetic interaction matrices D[slope, mode] per (WFS, reconstruction layer) block "
    "[rad/m], with the WFS subaperture geometry.",
    required_conditions=("elevation_deg",),
    datasets=(
        DatasetSpec("layer/*/*/modal", "rad/m", ("slope", "mode"), "D on the layer's modes"),
        *_GEOMETRY_SPECS,
    ),
)

STAGE = Stage(
    name="interaction",
    product_type=INTERACTION,
    compute=compute,
    reads=READS,
    inputs=("modal_bases",),
    conditions=("elevation_deg", "pfdm_rotation_deg"),
    description="Synthetic interaction matrices of every (WFS, DM) pair, with sensitivities.",
    estimate=lambda cfg: _estimate(cfg, sum(dm.n_modes for dm in cfg.dms)),
    gate=GateCoverage(
        ("not_read_by_rtc",),
        reason="a factor only: the RTC reads its DM blocks as polc's D_DM (judged there, "
        "against the runner's own interaction) and its LGS blocks through the degraded "
        "command matrices",
    ),
)
LAYER_STAGE = Stage(
    name="layer_interaction",
    product_type=LAYER_INTERACTION,
    compute=compute_layers,
    reads=LAYER_READS,
    inputs=("modal_bases",),
    conditions=("elevation_deg",),
    description="Synthetic interaction matrices of every (WFS, reconstruction layer) pair.",
    estimate=lambda cfg: _estimate(cfg, sum(ly.n_modes for ly in cfg.reconstruction)),
    gate=GateCoverage(
        ("not_read_by_rtc",),
        reason="a factor only, of the reconstructor and of Mc (its LGS centroids are read by "
        "mc_factors): the RTC reads the command matrix built from it",
    ),
)
STAGES = (STAGE, LAYER_STAGE)
