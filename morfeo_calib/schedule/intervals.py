"""How far the geometry may move before a matrix must change: node spacings and update
intervals (seed Sec. "Reconstruction Reference System and Matrix Updates").

HO (LGS tomography → DM commands). Layers and DMs sit at fixed distances ``d`` along the
line of sight; two effects of the elevation move what the LGS WFSs see on each plane:

* *post-focal DM rotation*: a post-focal DM turns relative to the de-rotated LGS WFSs by
  the change of elevation, moving its meta-pupil edge (radius ``r_edge``) by
  ``r_edge`` per radian of elevation (tangentially);
* *LGS footprint expansion*: a pupil point ``x`` maps on the plane to
  ``x (1 − d/L) + θ d`` with ``L = H_Na / cos z``; at the pupil edge ``|x| = D/2`` it moves
  radially by ``(D/2) d sin z / H_Na`` per radian of zenith angle.

At the worst point the two are orthogonal, so the largest displacement per radian of
elevation is ``hypot(r_edge·[post-focal], (D/2) d sin z / H_Na)``; a node stays valid
while that displacement is below ``schedule.ho_threshold_pitch`` × the plane's pitch (DM
actuators and reconstruction-layer grids alike). The elevation step allowed is the
smallest over the planes; the update interval is that step over ``|dh/dt|``.

LO (tip-tilt and the other LO modes): a rotation ``Δρ`` of the NGS frame relative to M4
couples tip into tilt by ``sin Δρ``; the node spacing is ``asin(schedule.lo_tilt_error)``
(2 % → 1.146°). Ref (truth sensing): the rotation that moves the pupil edge by
``schedule.ref_threshold_subap`` of a Ref subaperture, ``Δρ = 2 thr / n_subap``
(8×8: 1.43°). Their intervals are these angles over the field-rotation rate ``|dq/dt|``.

Every function returns SI values (radians, metres, seconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig


@dataclass(frozen=True)
class HOPlane:
    """A plane whose grid the HO products sample: a DM or a reconstruction layer."""

    name: str
    kind: str  # "dm" | "layer"
    distance_m: float
    pitch_m: float
    edge_radius_m: float
    post_focal: bool


def post_focal_dms(cfg: SystemConfig) -> tuple[str, ...]:
    """The DMs that rotate with the Nasmyth platform (``schedule.post_focal_dms``; by
    default every DM but the first, M4)."""
    names = cfg.schedule.post_focal_dms
    return tuple(names) if names is not None else tuple(dm.name for dm in cfg.dms[1:])


def ho_planes(cfg: SystemConfig) -> list[HOPlane]:
    pf = set(post_focal_dms(cfg))
    out = [
        HOPlane(
            dm.name,
            "dm",
            dm.conjugation_m,
            dm.pitch_m,
            0.5 * derived.plane_metapupil_m(cfg, dm.conjugation_m),
            dm.name in pf,
        )
        for dm in cfg.dms
    ]
    out += [
        HOPlane(
            f"L{i}",
            "layer",
            ly.distance_m,
            ly.pitch_m,
            0.5 * derived.plane_metapupil_m(cfg, ly.distance_m),
            False,
        )
        for i, ly in enumerate(cfg.reconstruction)
    ]
    return out


def footprint_expansion_per_rad(
    diameter_m: float, distance_m: float, sodium_altitude_m: float, zenith: float
) -> float:
    """Radial motion of the LGS footprint edge on a plane at ``distance_m`` per radian of
    zenith angle [m/rad]: ``(D/2) d sin z / H_Na``."""
    return 0.5 * diameter_m * distance_m * math.sin(zenith) / sodium_altitude_m


def plane_displacement_per_rad(cfg: SystemConfig, plane: HOPlane, zenith: float) -> float:
    """Largest displacement on ``plane`` per radian of elevation [m/rad] (module doc)."""
    rot = plane.edge_radius_m if plane.post_focal else 0.0
    exp = footprint_expansion_per_rad(
        cfg.telescope.diameter_m, plane.distance_m, cfg.lgs.sodium_altitude_m, zenith
    )
    return math.hypot(rot, exp)


def ho_elevation_step(cfg: SystemConfig, zenith: float) -> tuple[float, str]:
    """Elevation change [rad] that moves some plane by the threshold at ``zenith``
    [rad], and the name of that plane."""
    thr = cfg.schedule.ho_threshold_pitch
    best = (math.inf, "")
    for p in ho_planes(cfg):
        per_rad = plane_displacement_per_rad(cfg, p, zenith)
        if per_rad > 0:
            best = min(best, (thr * p.pitch_m / per_rad, p.name))
    return best


def ho_allowed_step(cfg: SystemConfig) -> tuple[float, str]:
    """The largest uniform elevation node spacing [rad] valid down to the horizon limit
    (the footprint term grows with the zenith angle, so the lowest elevation binds)."""
    z_max = math.radians(90.0 - cfg.schedule.min_elevation_deg)
    return ho_elevation_step(cfg, z_max)


def ho_interval_s(cfg: SystemConfig, zenith: float, elevation_rate: float) -> float:
    """Time [s] for the HO geometry to move by the threshold at this zenith angle [rad]
    and elevation rate [rad/s]."""
    step, _ = ho_elevation_step(cfg, zenith)
    return step / abs(elevation_rate) if elevation_rate else math.inf


def footprint_interval_s(
    diameter_m: float,
    distance_m: float,
    sodium_altitude_m: float,
    zenith: float,
    pitch_m: float,
    threshold_pitch: float,
    elevation_rate: float,
) -> float:
    """Time [s] for the footprint expansion alone to reach ``threshold_pitch`` × pitch on
    one plane (the seed's "geometric analysis of the footprint expansion rate")."""
    per_rad = footprint_expansion_per_rad(diameter_m, distance_m, sodium_altitude_m, zenith)
    return threshold_pitch * pitch_m / (per_rad * abs(elevation_rate))


def lo_angle(cfg: SystemConfig) -> float:
    """LO node spacing [rad]: the field rotation whose tip/tilt cross-coupling ``sin Δρ``
    is ``schedule.lo_tilt_error``."""
    return math.asin(cfg.schedule.lo_tilt_error)


def ref_angle(cfg: SystemConfig) -> float | None:
    """Ref node spacing [rad]: the rotation moving the pupil edge (radius D/2) by
    ``schedule.ref_threshold_subap`` of the finest Ref subaperture (D/n); ``None``
    without Ref WFS."""
    n = [w.n_subap for w in cfg.wfs if w.kind == "ref"]
    if not n:
        return None
    return 2.0 * cfg.schedule.ref_threshold_subap / max(n)


def field_interval_s(angle: float, field_rotation_rate: float) -> float:
    """Time [s] for the field to turn by ``angle`` [rad] at ``field_rotation_rate`` [rad/s]."""
    return angle / abs(field_rotation_rate) if field_rotation_rate else math.inf
