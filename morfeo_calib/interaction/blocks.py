"""Interaction-matrix blocks of a configuration: every (WFS, DM) and (WFS, layer) pair.

Each block is independent of the others (a pure function of the configuration, the
zenith angle, the plane's modal basis and an optional mis-registration), so the blocks
can be computed in parallel; :func:`interaction_blocks` computes them all in one call,
sharing the WFS geometry and each plane's modal basis.

* ``zonal``: ``D[slope, actuator]`` [rad of slope per m of command], ``scipy.sparse`` CSR,
  from :func:`~morfeo_calib.interaction.shack_hartmann.zonal_interaction_matrix`;
* ``modal``: ``D[slope, mode] = zonal @ M2C`` [rad per m RMS of mode], dense, in the
  configuration's ``compute.dtype``.

Slopes follow DESIGN.md (x then y, valid subapertures in row-major order, lenslet-frame
axes); the geometry of a block is the affine map lenslet frame → plane frame, which
holds the lenslet rotation, the cone (LGS range ``h_Na × airmass``: compression
``1 − h/H``, shift ``θ h``) and the mis-registration of a DM
(:mod:`morfeo_calib.optics.misregistration`). Layers are virtual: they take no
mis-registration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.interaction.shack_hartmann import (
    SubapertureSegments,
    subaperture_segments,
    zonal_interaction_matrix,
)
from morfeo_calib.modes.influence import DEFAULT_TOL
from morfeo_calib.modes.low_order import default_spacing
from morfeo_calib.modes.planes import ModalBasis, PlaneModel, modal_basis, plane_models
from morfeo_calib.optics.footprint import Footprint
from morfeo_calib.optics.misregistration import AffineMap, Misregistration, lenslet_to_plane
from morfeo_calib.sensors.lenslets import LensletGrid

MisregSpec = Misregistration | Mapping[str | tuple[str, str], Misregistration] | None


@dataclass(frozen=True, eq=False)
class WFSGeometry:
    """A WFS at given conditions: its source, lenslet grid and subaperture boundary segments."""

    name: str
    source: derived.Source
    grid: LensletGrid
    segments: SubapertureSegments

    @property
    def valid(self) -> np.ndarray:
        return self.segments.valid

    @property
    def n_slopes(self) -> int:
        return self.segments.n_slopes


@dataclass(frozen=True, eq=False)
class InteractionBlock:
    """One (WFS, plane) block and its geometry (see module docstring for units)."""

    wfs: str
    plane: str
    kind: str  # "dm" | "layer"
    zonal: sparse.csr_matrix
    modal: np.ndarray | None
    plane_map: AffineMap
    footprint: Footprint
    misregistration: Misregistration | None


def wfs_geometry(
    cfg: SystemConfig,
    wfs_name: str,
    zenith_angle_deg: float | None = None,
    oversampling: int | None = None,
) -> WFSGeometry:
    """Source, lenslet grid and boundary segments of the WFS ``wfs_name``."""
    sensors = {w.name: w for w in cfg.wfs}
    if wfs_name not in sensors:
        raise KeyError(f"no WFS named {wfs_name!r}; known: {sorted(sensors)}")
    w = sensors[wfs_name]
    grid = derived.lenslet_grid(cfg, w)
    segments = subaperture_segments(
        grid, derived.pupil(cfg), derived.valid_subaperture_map(cfg, w), oversampling
    )
    return WFSGeometry(w.name, derived.wfs_source(cfg, w, zenith_angle_deg), grid, segments)


def block_geometry(
    cfg: SystemConfig,
    geometry: WFSGeometry,
    plane: PlaneModel,
    misregistration: Misregistration | None = None,
) -> tuple[AffineMap, Footprint]:
    """Lenslet-frame → plane-frame map and the pupil footprint of one (WFS, plane) pair."""
    src = geometry.source
    amap = lenslet_to_plane(
        geometry.grid, src.theta_x, src.theta_y, src.range_m, plane.distance_m, misregistration
    )
    return amap, derived.footprint_on(cfg, src, plane.distance_m)


def _m2c_array(m2c: ModalBasis | np.ndarray | None) -> np.ndarray | None:
    if m2c is None:
        return None
    return m2c.m2c if isinstance(m2c, ModalBasis) else np.asarray(m2c)


def interaction_block(
    cfg: SystemConfig,
    wfs: str | WFSGeometry,
    plane: str | PlaneModel,
    zenith_angle_deg: float | None = None,
    misregistration: Misregistration | None = None,
    m2c: ModalBasis | np.ndarray | None = None,
    tol: float = DEFAULT_TOL,
) -> InteractionBlock:
    """One block: zonal always, modal when ``m2c`` (e.g. :func:`modal_basis`) is given.

    ``wfs``/``plane`` are names (DM names, ``L{i}`` for layers) or precomputed
    :class:`WFSGeometry`/:class:`PlaneModel`; a WFSGeometry carries its own conditions and
    then ``zenith_angle_deg`` is not used.
    """
    geom = wfs if isinstance(wfs, WFSGeometry) else wfs_geometry(cfg, wfs, zenith_angle_deg)
    pm = plane if isinstance(plane, PlaneModel) else plane_models(cfg)[plane]
    if pm.kind == "layer" and misregistration is not None:
        raise ValueError(f"layer {pm.name} is virtual: it takes no mis-registration")
    amap, fp = block_geometry(cfg, geom, pm, misregistration)
    zonal = zonal_interaction_matrix(geom.segments, amap, pm.positions, pm.influence, tol)
    mc = _m2c_array(m2c)
    modal = None
    if mc is not None:
        modal = np.asarray(zonal @ mc).astype(cfg.compute.dtype, copy=False)
    return InteractionBlock(geom.name, pm.name, pm.kind, zonal, modal, amap, fp, misregistration)


def resolve_misregistration(
    spec: MisregSpec, wfs: str, plane: PlaneModel
) -> Misregistration | None:
    """Mis-registration of (wfs, plane): one for all DMs, or a map keyed (wfs, dm) or dm."""
    if spec is None or plane.kind != "dm":
        return None
    if isinstance(spec, Misregistration):
        return spec
    return spec.get((wfs, plane.name), spec.get(plane.name))


def interaction_blocks(
    cfg: SystemConfig,
    zenith_angle_deg: float | None = None,
    misreg: MisregSpec = None,
    modal: bool = True,
    wfs_names: list[str] | None = None,
    plane_names: list[str] | None = None,
    tol: float = DEFAULT_TOL,
) -> dict:
    """Every (WFS, plane) block of the configuration, with its geometry.

    Returns ``{"zenith_angle_deg", "wfs": {name: WFSGeometry}, "planes": {name:
    PlaneModel}, "bases": {name: ModalBasis} (when ``modal``), "blocks": {(wfs, plane):
    InteractionBlock}}``; WFS in config order, planes DMs first then layers.
    """
    z = cfg.atmosphere.zenith_angle_deg if zenith_angle_deg is None else zenith_angle_deg
    names = [w.name for w in cfg.wfs] if wfs_names is None else list(wfs_names)
    planes = plane_models(cfg)
    if plane_names is not None:
        planes = {n: planes[n] for n in plane_names}
    geoms = {n: wfs_geometry(cfg, n, z) for n in names}
    bases = {n: modal_basis(cfg, p) for n, p in planes.items()} if modal else {}
    blocks = {}
    for wn, geom in geoms.items():
        for pn, pm in planes.items():
            blocks[(wn, pn)] = interaction_block(
                cfg,
                geom,
                pm,
                misregistration=resolve_misregistration(misreg, wn, pm),
                m2c=bases.get(pn),
                tol=tol,
            )
    out = {"zenith_angle_deg": z, "wfs": geoms, "planes": planes, "blocks": blocks}
    if modal:
        out["bases"] = bases
    return out


def default_steps(plane: PlaneModel) -> dict[str, float]:
    """Central-difference steps: 1e-3 pitch of displacement (at the meta-pupil edge)."""
    pitch = 4.0 * default_spacing(plane.positions, plane.influence)
    rel = 1e-3 * pitch / (0.5 * plane.metapupil_m)
    return {
        "shift_x_m": 1e-3 * pitch,
        "shift_y_m": 1e-3 * pitch,
        "rotation_rad": rel,
        "magnification": rel,
        "anamorphosis_0": rel,
        "anamorphosis_45": rel,
    }


def misregistration_sensitivities(
    cfg: SystemConfig,
    wfs: str | WFSGeometry,
    dm: str | PlaneModel,
    zenith_angle_deg: float | None = None,
    misregistration: Misregistration | None = None,
    steps: Mapping[str, float] | None = None,
    tol: float = DEFAULT_TOL,
) -> dict[str, sparse.csr_matrix]:
    """``∂D_zonal/∂p`` for each mis-registration parameter ``p`` at ``misregistration``.

    Central differences of the analytic (closed-form) model, ``(D(p+δ) − D(p−δ)) / 2δ``
    (error O(δ²)); units rad per m of command per unit of ``p`` (m, rad, or 1). Multiply by
    an M2C on the right for modal sensitivities.
    """
    geom = wfs if isinstance(wfs, WFSGeometry) else wfs_geometry(cfg, wfs, zenith_angle_deg)
    pm = dm if isinstance(dm, PlaneModel) else plane_models(cfg)[dm]
    base = Misregistration() if misregistration is None else misregistration
    st = default_steps(pm) if steps is None else dict(steps)
    out = {}
    for name in Misregistration.parameter_names():
        delta = st[name]
        if not (delta > 0 and math.isfinite(delta)):
            raise ValueError(f"step for {name} must be positive, got {delta}")
        v = getattr(base, name)
        plus = interaction_block(
            cfg, geom, pm, misregistration=base.with_(**{name: v + delta}), tol=tol
        ).zonal
        minus = interaction_block(
            cfg, geom, pm, misregistration=base.with_(**{name: v - delta}), tol=tol
        ).zonal
        out[name] = ((plus - minus) / (2.0 * delta)).tocsr()
    return out
