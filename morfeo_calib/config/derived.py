"""Quantities derived from a :class:`SystemConfig`; computed here, never typed in.

All functions are pure and return SI values (metres, radians). Functions that depend on
the observing conditions take ``zenith_angle_deg``; ``None`` means the configuration's
own ``atmosphere.zenith_angle_deg``.

* airmass ``X = 1/cos z``; LGS range ``H = h_Na · X`` (seed "Reconstruction Reference
  System": layers and DMs sit at fixed distances along the line of sight, the sodium
  layer does not);
* r0 at the reference wavelength from the seeing: ``r0 = 0.98 λ / seeing`` (Kolmogorov),
  along the line of sight ``r0 · X^(−3/5)``;
* footprints on each reconstruction layer and DM (:mod:`morfeo_calib.optics.footprint`);
* meta-pupils cover the technical field; DM actuator counts and layer zonal counts are
  those of :func:`morfeo_calib.optics.grids.square_grid_positions` on them;
* valid subapertures from the pupil and each lenslet grid
  (:mod:`morfeo_calib.sensors.lenslets`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from morfeo_calib.config.conditions import elevation_from_zenith
from morfeo_calib.config.models import (
    DeformableMirror,
    DirectionRing,
    ReconstructionLayer,
    SystemConfig,
    WavefrontSensor,
)
from morfeo_calib.optics.footprint import Footprint, footprint, metapupil_diameter
from morfeo_calib.optics.grids import square_grid_positions
from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid, PupilImage, valid_subapertures
from morfeo_calib.units import ARCSEC, DEG, NM

#: Seed Table 4 (``tab:proj``): (radius ″, number of directions, weight per direction).
PROJECTION_PRESETS: dict[str, tuple[DirectionRing, ...]] = {
    "large_science_fov": (
        DirectionRing(radius_arcsec=0.0, n_directions=1, weight_per_direction=0.0562),
        DirectionRing(radius_arcsec=30.0, n_directions=8, weight_per_direction=0.1124),
        DirectionRing(radius_arcsec=80.0, n_directions=8, weight_per_direction=0.0056),
    ),
    "small_science_fov": (
        DirectionRing(radius_arcsec=0.0, n_directions=1, weight_per_direction=0.0562),
        DirectionRing(radius_arcsec=10.0, n_directions=8, weight_per_direction=0.1124),
        DirectionRing(radius_arcsec=80.0, n_directions=8, weight_per_direction=0.0056),
    ),
}


@dataclass(frozen=True)
class Source:
    """A guide star or science direction: direction [rad], range [m] (inf for NGS)."""

    name: str
    kind: str  # "lgs" | "ngs" | "science"
    theta_x: float
    theta_y: float
    range_m: float

    @property
    def theta(self) -> float:
        return math.hypot(self.theta_x, self.theta_y)


# ------------------------------------------------------------------ conditions


def zenith_angle(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> float:
    """Zenith angle [rad]."""
    z = cfg.atmosphere.zenith_angle_deg if zenith_angle_deg is None else zenith_angle_deg
    return z * DEG


def airmass(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> float:
    return 1.0 / math.cos(zenith_angle(cfg, zenith_angle_deg))


def lgs_range_m(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> float:
    """Distance to the sodium layer along the line of sight [m]: ``h_Na · airmass``."""
    return cfg.lgs.sodium_altitude_m * airmass(cfg, zenith_angle_deg)


def r0_zenith_m(cfg: SystemConfig) -> float:
    """Fried parameter at zenith at the reference wavelength [m]."""
    atm = cfg.atmosphere
    if atm.r0_m is not None:
        return atm.r0_m
    if atm.seeing_arcsec is None:  # the validators reject this; a model built past them
        raise ValueError("atmosphere: give exactly one of 'seeing_arcsec' or 'r0_m' (neither)")
    lam = atm.reference_wavelength_nm * NM
    return 0.98 * lam / (atm.seeing_arcsec * ARCSEC)


def r0_los_m(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> float:
    """Fried parameter along the line of sight at the reference wavelength [m]."""
    return r0_zenith_m(cfg) * airmass(cfg, zenith_angle_deg) ** (-3.0 / 5.0)


# ------------------------------------------------------------------ sources


def lgs_sources(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> list[Source]:
    rng = lgs_range_m(cfg, zenith_angle_deg)
    r = cfg.lgs.radius_arcsec * ARCSEC
    return [
        Source(f"LGS{k + 1}", "lgs", r * math.cos(pa * DEG), r * math.sin(pa * DEG), rng)
        for k, pa in enumerate(cfg.lgs.position_angles_deg)
    ]


def ngs_sources(cfg: SystemConfig) -> list[Source]:
    out = []
    for s in cfg.ngs:
        r = s.radius_arcsec * ARCSEC
        pa = s.position_angle_deg * DEG
        out.append(Source(s.name, "ngs", r * math.cos(pa), r * math.sin(pa), math.inf))
    return out


def sources(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> dict[str, Source]:
    """Every guide star by name (LGS first, then NGS, in configuration order)."""
    return {s.name: s for s in lgs_sources(cfg, zenith_angle_deg) + ngs_sources(cfg)}


def wfs_source(
    cfg: SystemConfig, wfs: WavefrontSensor, zenith_angle_deg: float | None = None
) -> Source:
    """The guide star of ``wfs``. An NGS WFS reads only the NGS asterism (not the LGS
    constellation or the zenith angle, which fix the LGS range only)."""
    if wfs.kind != "lgs":
        ngs = {s.name: s for s in ngs_sources(cfg)}
        if wfs.source in ngs:
            return ngs[wfs.source]
    return sources(cfg, zenith_angle_deg)[wfs.source]


def launch_positions_m(cfg: SystemConfig) -> np.ndarray:
    """Launch-telescope positions (n_lgs, 2) [m] in the pupil plane."""
    pas = cfg.lgs.launch_position_angles_deg or cfg.lgs.position_angles_deg
    a = np.asarray(pas, dtype=float) * DEG
    return cfg.lgs.launch_radius_m * np.column_stack([np.cos(a), np.sin(a)])


def projection_rings(cfg: SystemConfig) -> tuple[DirectionRing, ...]:
    p = cfg.projection
    if p.field == "custom":
        return p.rings or ()
    return PROJECTION_PRESETS[p.field]


def projection_directions(cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray]:
    """Directions (n, 2) [rad] and weights (n,) normalised to sum exactly to 1."""
    th, w = [], []
    for ring in projection_rings(cfg):
        r = ring.radius_arcsec * ARCSEC
        for k in range(ring.n_directions):
            a = ring.start_angle_deg * DEG + 2.0 * math.pi * k / ring.n_directions
            th.append((r * math.cos(a), r * math.sin(a)))
            w.append(ring.weight_per_direction)
    w_arr = np.asarray(w, dtype=float)
    return np.asarray(th, dtype=float).reshape(-1, 2), w_arr / w_arr.sum()


def raw_projection_weight_sum(cfg: SystemConfig) -> float:
    return float(sum(r.n_directions * r.weight_per_direction for r in projection_rings(cfg)))


# ------------------------------------------------------------------ pupil and planes


def pupil(cfg: SystemConfig) -> PupilGeometry:
    t = cfg.telescope
    return PupilGeometry(
        diameter=t.diameter_m,
        obstruction_ratio=t.obstruction_ratio,
        n_spiders=t.n_spiders,
        spider_width=t.spider_width_m,
        spider_angle=t.spider_angle_deg * DEG,
    )


def pupil_pixel_m(cfg: SystemConfig) -> float:
    return cfg.telescope.diameter_m / cfg.telescope.pupil_samples


def technical_fov_radius(cfg: SystemConfig) -> float:
    return 0.5 * cfg.telescope.technical_fov_arcsec * ARCSEC


def plane_metapupil_m(cfg: SystemConfig, distance_m: float) -> float:
    """Meta-pupil diameter [m] of a plane at ``distance_m`` over the technical field."""
    return metapupil_diameter(cfg.telescope.diameter_m, technical_fov_radius(cfg), distance_m)


def plane_inner_radius_m(cfg: SystemConfig, distance_m: float) -> float:
    """Radius [m] of the central disc no direction of the technical field sees."""
    r_obs = 0.5 * cfg.telescope.diameter_m * cfg.telescope.obstruction_ratio
    return max(0.0, r_obs - technical_fov_radius(cfg) * distance_m)


def plane_grid(cfg: SystemConfig, distance_m: float, pitch_m: float) -> np.ndarray:
    """Element positions (n, 2) [m] of a zonal grid on the plane's meta-pupil."""
    return square_grid_positions(
        0.5 * plane_metapupil_m(cfg, distance_m),
        pitch_m,
        inner_radius=plane_inner_radius_m(cfg, distance_m),
    )


def actuator_reach_m(dm: DeformableMirror) -> float:
    """Distance [m] at which ``dm``'s Gaussian influence function falls to
    ``actuator_min_influence`` of its peak: ``p·√(ln(1/t)/ln(1/c))`` (``c`` the coupling)."""
    c = dm.influence.coupling
    return dm.pitch_m * math.sqrt(math.log(1.0 / dm.actuator_min_influence) / math.log(1.0 / c))


def dm_actuator_positions(cfg: SystemConfig, dm: DeformableMirror) -> np.ndarray:
    """Actuator centres (n, 2) [m] of ``dm`` in its plane (``DeformableMirror`` docstring):
    the explicit list, or the grid actuators kept by their centre (within half a pitch of
    the lit annulus) or by the reach of their influence function."""
    if dm.actuator_positions_m is not None:
        return np.array(dm.actuator_positions_m, dtype=float).reshape(-1, 2)
    if dm.actuator_selection == "influence":
        return square_grid_positions(
            0.5 * plane_metapupil_m(cfg, dm.conjugation_m),
            dm.pitch_m,
            inner_radius=plane_inner_radius_m(cfg, dm.conjugation_m),
            margin=actuator_reach_m(dm) / dm.pitch_m,
        )
    return plane_grid(cfg, dm.conjugation_m, dm.pitch_m)


def layer_grid_positions(cfg: SystemConfig, layer: ReconstructionLayer) -> np.ndarray:
    return plane_grid(cfg, layer.distance_m, layer.pitch_m)


def footprint_on(cfg: SystemConfig, src: Source, distance_m: float) -> Footprint:
    """Footprint of the pupil seen from ``src`` on the plane at ``distance_m`` [m]."""
    return footprint(cfg.telescope.diameter_m, src.theta_x, src.theta_y, src.range_m, distance_m)


# ------------------------------------------------------------------ sensors


def pupil_image(wfs: WavefrontSensor) -> PupilImage:
    """The configured registration of the pupil image on ``wfs``'s lenslets."""
    r = wfs.pupil_registration
    return PupilImage(
        shift_x=r.shift_x_subap,
        shift_y=r.shift_y_subap,
        magnification=r.magnification,
        anamorphosis_0=r.anamorphosis_0,
        anamorphosis_45=r.anamorphosis_45,
    )


def lenslet_grid(cfg: SystemConfig, wfs: WavefrontSensor) -> LensletGrid:
    return LensletGrid(
        wfs.n_subap, cfg.telescope.diameter_m, wfs.lenslet_rotation_deg * DEG, pupil_image(wfs)
    )


@lru_cache(maxsize=64)
def _valid_map_cached(
    n: int,
    diameter: float,
    rotation: float,
    pupil_geom: PupilGeometry,
    threshold: float,
    image: PupilImage,
) -> np.ndarray:
    m = valid_subapertures(LensletGrid(n, diameter, rotation, image), pupil_geom, threshold)
    m.setflags(write=False)
    return m


def valid_subaperture_map(cfg: SystemConfig, wfs: WavefrontSensor) -> np.ndarray:
    """Boolean (n_subap, n_subap) map of valid subapertures (read-only, cached); they
    follow the registered pupil image (``wfs.pupil_registration``)."""
    return _valid_map_cached(
        wfs.n_subap,
        cfg.telescope.diameter_m,
        wfs.lenslet_rotation_deg * DEG,
        pupil(cfg),
        wfs.illumination_threshold,
        pupil_image(wfs),
    )


def n_valid_subapertures(cfg: SystemConfig, wfs: WavefrontSensor) -> int:
    return int(valid_subaperture_map(cfg, wfs).sum())


def n_slopes(cfg: SystemConfig, wfs: WavefrontSensor) -> int:
    return 2 * n_valid_subapertures(cfg, wfs)


# ------------------------------------------------------------------ summary


def summary(cfg: SystemConfig, zenith_angle_deg: float | None = None) -> dict:
    """The derived geometry as plain JSON-able values, for ``config show`` and products."""
    z = cfg.atmosphere.zenith_angle_deg if zenith_angle_deg is None else zenith_angle_deg
    srcs = sources(cfg, z)
    planes = [("layer", f"L{i}", ly.distance_m) for i, ly in enumerate(cfg.reconstruction)] + [
        ("dm", dm.name, dm.conjugation_m) for dm in cfg.dms
    ]
    fps = {}
    for w in cfg.wfs:
        src = srcs[w.source]
        fps[w.name] = {
            name: {
                "diameter_m": fp.diameter,
                "shift_x_m": fp.x,
                "shift_y_m": fp.y,
            }
            for _, name, h in planes
            for fp in [footprint_on(cfg, src, h)]
        }
    return {
        "zenith_angle_deg": z,
        "elevation_deg": elevation_from_zenith(z),
        "airmass": airmass(cfg, z),
        "lgs_range_m": lgs_range_m(cfg, z),
        "r0_zenith_m": r0_zenith_m(cfg),
        "r0_los_m": r0_los_m(cfg, z),
        "pupil_pixel_m": pupil_pixel_m(cfg),
        "wfs": {
            w.name: {
                "kind": w.kind,
                "source": w.source,
                "subaperture_m": cfg.telescope.diameter_m / w.n_subap,
                "valid_subapertures": n_valid_subapertures(cfg, w),
                "slopes": n_slopes(cfg, w),
                "integration_time_s": 1.0 / w.frame_rate_hz,
            }
            for w in cfg.wfs
        },
        "dms": {
            dm.name: {
                "metapupil_m": plane_metapupil_m(cfg, dm.conjugation_m),
                "actuators": int(len(dm_actuator_positions(cfg, dm))),
                "controlled_modes": dm.n_modes,
            }
            for dm in cfg.dms
        },
        "layers": {
            f"L{i}": {
                "distance_m": ly.distance_m,
                "metapupil_m": plane_metapupil_m(cfg, ly.distance_m),
                "zonal_elements": int(len(layer_grid_positions(cfg, ly))),
                "modes": ly.n_modes,
            }
            for i, ly in enumerate(cfg.reconstruction)
        },
        "footprints": fps,
        "projection_directions": int(len(projection_directions(cfg)[1])),
    }
