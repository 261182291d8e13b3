"""Stage ``virtual_to_physical``: ``Π_misreg`` per DM (seed Eq. comm_mat).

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

import math

import numpy as np

from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.pipeline.stage import Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.projection.misreg import virtual_to_physical
from morfeo_calib.schedule.conditions import dm_placement


def dm_misregistration(dm) -> Misregistration:
    """The configured mis-registration of a DM as a geometry object (SI: radians)."""
    m = dm.misregistration
    return Misregistration(
        m.shift_x_m,
        m.shift_y_m,
        math.radians(m.rotation_deg),
        m.magnification,
        m.anamorphosis_0,
        m.anamorphosis_45,
    )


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


STAGE = Stage(
    "virtual_to_physical",
    "virtual_to_physical",
    _compute,
    reads=("telescope", "dms", "schedule.post_focal_dms"),
    inputs=("modal_bases",),
    conditions=("pfdm_rotation_deg",),
    description="Π_misreg: ideal to physical DM commands.",
)
