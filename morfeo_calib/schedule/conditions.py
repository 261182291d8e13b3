"""The two time-dependent conditions the products carry, and how a stage reads them.

* ``pfdm_rotation_deg`` — rotation of the post-focal DMs relative to the LGS WFSs
  [deg, from +x towards +y], ``nasmyth_sign · (elevation − pfdm_reference_elevation_deg)``
  (:func:`~morfeo_calib.schedule.geometry.pfdm_rotation_rad`). It is a condition of the DM
  interaction blocks (``interaction``), of ``Π_misreg`` (``virtual_to_physical``) and of
  what follows (command, POLC and degraded command matrices). The layer interaction, the
  tomographic reconstructors and the projection ``P`` live in the fixed reference frame
  (pupil, LGS, M4, layers) and do not read it.
* ``field_rotation_deg`` — rotation of the NGS sub-system (asterism and NGS WFS lenslet
  axes) in that reference frame [deg, from +x towards +y]: the parallactic angle. The
  configured NGS position angles and LO/Ref lenslet rotations are those at field
  rotation 0 (target on the meridian). It is the condition of ``lo_reconstructor``,
  ``ref_reconstructor`` and ``multirate_lut``.

A node without the condition is at angle 0 (the configured geometry), so the products of
a plain ``build`` keep their keys.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.optics.misregistration import Misregistration, rotation_matrix

PFDM_ROTATION = "pfdm_rotation_deg"
FIELD_ROTATION = "field_rotation_deg"


def pfdm_rotation_deg(conditions: Mapping[str, Any]) -> float:
    return float(conditions.get(PFDM_ROTATION, 0.0) or 0.0)


def field_rotation_deg(conditions: Mapping[str, Any]) -> float:
    return float(conditions.get(FIELD_ROTATION, 0.0) or 0.0)


def rotated(m: Misregistration, angle_rad: float) -> Misregistration:
    """``m`` followed by a rotation of the whole DM by ``angle_rad`` about the optical
    axis: ``F'(a) = R(ρ) F(a) = R(ρ + rot) S a + R(ρ) shift``."""
    if angle_rad == 0.0:
        return m
    sx, sy = rotation_matrix(angle_rad) @ [m.shift_x_m, m.shift_y_m]
    return m.with_(
        shift_x_m=float(sx), shift_y_m=float(sy), rotation_rad=m.rotation_rad + angle_rad
    )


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


def dm_placement(cfg: SystemConfig, dm, conditions: Mapping[str, Any]) -> Misregistration:
    """The placement of ``dm`` as the LGS WFSs see it at this node: its configured
    mis-registration, turned by ``pfdm_rotation_deg`` when it is post-focal."""
    from morfeo_calib.schedule.intervals import post_focal_dms

    m = dm_misregistration(dm)
    if dm.name not in post_focal_dms(cfg):
        return m
    return rotated(m, math.radians(pfdm_rotation_deg(conditions)))


def ngs_frame(cfg: SystemConfig, conditions: Mapping[str, Any]) -> SystemConfig:
    """``cfg`` with the NGS asterism and the LO/Ref WFS lenslets turned by
    ``field_rotation_deg`` (unchanged at 0)."""
    rho = field_rotation_deg(conditions)
    if rho == 0.0:
        return cfg
    ngs = tuple(
        s.model_copy(update={"position_angle_deg": s.position_angle_deg + rho}) for s in cfg.ngs
    )
    wfs = tuple(
        w.model_copy(update={"lenslet_rotation_deg": w.lenslet_rotation_deg + rho})
        if w.kind in ("lo", "ref")
        else w
        for w in cfg.wfs
    )
    return cfg.model_copy(update={"ngs": ngs, "wfs": wfs})
