"""Calibrated models of the NCPA: the LGS-path flexure and the Ref differential NCPA.

Basis. Both are expanded on Zernike polynomials (Noll order and normalisation,
:mod:`morfeo_calib.modes.zernike`) over the telescope pupil of diameter ``D`` (unit disc
of radius ``D/2``), coefficients in metres RMS. The LUT basis is Noll 5 … ``basis_max_noll``
(tip, tilt and focus are the LO loop's).

LGS path (``ncpa.lgs_terms``, :class:`~morfeo_calib.config.models.LGSNCPATerm`): each
coefficient is a smooth function of elevation (the gravity vector in the relay frame:
``cos el``, ``sin el``), derotation angle ``ρ`` (a term fixed to the rotating
structure: ``cos kρ``, ``sin kρ``) and sodium mean altitude ``h`` (a refocus of the LGS
path, ``∝ 1/h``: ``(h − h₀)·h₀/h``). It is a pupil-plane aberration common to every LGS
WFS.

Ref path (``ncpa.ref_terms``, :class:`~morfeo_calib.config.models.RefNCPATerm`): the
differential NCPA of an NGS at position (x, y) in the relay's field, relative to the
science field centre, a low-order polynomial of ``(x, y)/r_tech`` with ``r_tech`` half the
technical field (80″ for MORFEO). The NGS rotate with the sky: a star at sky position
``θ`` sits at ``R(α)·θ`` in the relay frame, ``α`` the asterism rotation
(:func:`ngs_field_positions`).

Slopes: the geometric SH slopes [rad] of a pupil-plane OPD by
:func:`morfeo_calib.interaction.shack_hartmann.slopes_from_phase` (exact line integrals
over the subaperture boundaries for these polynomials), along the lenslet axes, in the
slope ordering of docs/conventions.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.units import ARCSEC, NM

#: Relative eigenvalue cutoff of the pupil-DM fit's normal matrix (:func:`modal_images`).
FIT_CUTOFF = 1e-12


def basis_noll(ncpa) -> tuple[int, ...]:
    """The LUT basis: Noll 5 … ``ncpa.basis_max_noll``."""
    return tuple(range(5, int(ncpa.basis_max_noll) + 1))


def lgs_coefficients(
    ncpa,
    basis: Sequence[int],
    elevation_deg: float,
    derotation_deg: float,
    sodium_altitude_m: float,
    reference_altitude_m: float,
) -> np.ndarray:
    """LGS-path Zernike coefficients [m RMS] on ``basis`` at one condition (module docstring)."""
    el = math.radians(elevation_deg)
    rho = math.radians(derotation_deg)
    h, h0 = float(sodium_altitude_m), float(reference_altitude_m)
    out = np.zeros(len(basis))
    index = {j: i for i, j in enumerate(basis)}
    for t in ncpa.lgs_terms:
        k = t.derotation_order
        a = (
            t.constant_nm
            + t.elevation_cos_nm * math.cos(el)
            + t.elevation_sin_nm * math.sin(el)
            + t.derotation_cos_nm * math.cos(k * rho)
            + t.derotation_sin_nm * math.sin(k * rho)
            + t.sodium_per_km_nm * (h - h0) * h0 / (h * 1000.0)
        )
        out[index[t.noll]] += a * NM
    return out


def lgs_table(ncpa, basis: Sequence[int], axes, reference_altitude_m: float) -> np.ndarray:
    """The model on every node of ``axes``: (n_el, n_rot, n_na, n_basis) [m RMS]."""
    nodes = axes.nodes()
    out = np.zeros(nodes.shape[:3] + (len(basis),))
    for idx in np.ndindex(*nodes.shape[:3]):
        e, r, h = nodes[idx]
        out[idx] = lgs_coefficients(ncpa, basis, e, r, h, reference_altitude_m)
    return out


def ngs_field_positions(cfg, names: Sequence[str], rotation_deg: float) -> np.ndarray:
    """(n, 2) positions [rad] in the relay frame of the NGS ``names``: the configured sky
    positions rotated by the asterism rotation ``rotation_deg`` (positive +x → +y)."""
    stars = {s.name: s for s in cfg.ngs}
    a = math.radians(rotation_deg)
    out = []
    for n in names:
        s = stars[n]
        pa = math.radians(s.position_angle_deg) + a
        r = s.radius_arcsec * ARCSEC
        out.append((r * math.cos(pa), r * math.sin(pa)))
    return np.asarray(out, dtype=float).reshape(-1, 2)


def ref_coefficients(
    ncpa, basis: Sequence[int], positions_rad: np.ndarray, technical_fov_arcsec: float
) -> np.ndarray:
    """Differential NCPA Zernike coefficients [m RMS] (n_positions, n_basis) at field
    ``positions_rad`` (n, 2) in the relay frame (module docstring)."""
    p = np.asarray(positions_rad, dtype=float).reshape(-1, 2)
    r_tech = 0.5 * technical_fov_arcsec * ARCSEC
    u, v = p[:, 0] / r_tech, p[:, 1] / r_tech
    out = np.zeros((p.shape[0], len(basis)))
    index = {j: i for i, j in enumerate(basis)}
    for t in ncpa.ref_terms:
        a = t.x_nm * u + t.y_nm * v + t.xx_nm * u**2 + t.xy_nm * u * v + t.yy_nm * v**2
        out[:, index[t.noll]] += a * NM
    return out


def pupil_opd(cfg, basis: Sequence[int], coefficients: np.ndarray, points: np.ndarray):
    """OPD [m] at pupil ``points`` (n, 2) [m] of Zernike ``coefficients`` on ``basis``."""
    z = zernike_basis(list(basis), points[:, 0], points[:, 1], 0.5 * cfg.telescope.diameter_m)
    return z @ np.asarray(coefficients, dtype=float)


def zernike_slopes(cfg, wfs_name: str, basis: Sequence[int]) -> np.ndarray:
    """``G[slope, k]`` [rad per m RMS]: slopes of WFS ``wfs_name`` for a unit pupil-plane
    Zernike ``basis[k]`` (module docstring). A pupil-plane phase fills every subaperture
    whatever the guide star's direction and range, so only the lenslet grid and the
    pupil are read (not the sources, nor the zenith angle that sets the LGS range)."""
    from morfeo_calib.config import derived
    from morfeo_calib.interaction.shack_hartmann import slopes_from_phase, subaperture_segments
    from morfeo_calib.optics.misregistration import lenslet_to_pupil

    sensors = {w.name: w for w in cfg.wfs}
    if wfs_name not in sensors:
        raise KeyError(f"no WFS named {wfs_name!r}; known: {sorted(sensors)}")
    w = sensors[wfs_name]
    grid = derived.lenslet_grid(cfg, w)
    segments = subaperture_segments(grid, derived.pupil(cfg), derived.valid_subaperture_map(cfg, w))
    amap = lenslet_to_pupil(grid)

    radius = 0.5 * cfg.telescope.diameter_m
    cols = []
    for j in basis:

        def phase(pts, j=j):
            return zernike_basis([j], pts[:, 0], pts[:, 1], radius)[:, 0]

        cols.append(slopes_from_phase(segments, amap, phase))
    return np.column_stack(cols) if cols else np.zeros((segments.n_slopes, 0))


def pupil_dm(cfg):
    """The DM conjugated closest to the pupil (the one a pupil-plane NCPA is fitted on)."""
    return min(cfg.dms, key=lambda d: d.conjugation_m)


def modal_images(cfg, basis: Sequence[int], m2c: dict[str, np.ndarray]) -> np.ndarray:
    """``M[dm_mode, k]`` [m per m RMS]: the HO modal offset (every DM's modes stacked in
    configuration order, m RMS of each mode) that puts the pupil-plane Zernike
    ``basis[k]`` on the pupil DM — its least-squares fit over the on-axis pupil by the pupil
    DM's modes (:func:`pupil_dm`), zero on the other DMs.

    The fit is solved from its normal equations in the zonal factorisation of the
    projection (:func:`~morfeo_calib.projection.overlaps.zonal_overlaps`, one direction):
    ``(Zᵀ S Z) x = Zᵀ Fᵀ z`` with ``S = FᵀF`` the actuator overlaps and ``F`` the sparse
    influence samples, so no dense ``pixels × modes`` array is formed (MORFEO: 160 080 ×
    4519, 5.8 GB, and a 20 GB SVD). Directions of the normal matrix below
    :data:`FIT_CUTOFF` of its largest eigenvalue (modes the pupil does not see) get no
    coefficient, as a pseudo-inverse."""
    from morfeo_calib.modes.influence import influence_matrix
    from morfeo_calib.modes.planes import plane_models
    from morfeo_calib.projection.overlaps import ZonalPlane, zonal_overlaps
    from morfeo_calib.projection.stage import _pupil_points

    dm = pupil_dm(cfg)
    plane = plane_models(cfg)[dm.name]
    pts, w = _pupil_points(cfg)
    zp = ZonalPlane(plane.positions, plane.influence, 0.0)
    ov = zonal_overlaps(pts, w, [zp], [], np.zeros((1, 2)), np.ones(1))
    z = zernike_basis(list(basis), pts[:, 0], pts[:, 1], 0.5 * cfg.telescope.diameter_m)
    f = influence_matrix(plane.positions, plane.influence, pts)
    zm = m2c[dm.name]
    normal = zm.T @ ov.s_dd @ zm
    rhs = zm.T @ np.asarray(f.T @ (w[:, None] * z))
    lam, vec = np.linalg.eigh(normal)
    keep = lam > FIT_CUTOFF * lam[-1]
    fit = vec[:, keep] @ ((vec[:, keep].T @ rhs) / lam[keep, None])
    sizes = [m2c[d.name].shape[1] for d in cfg.dms]
    out = np.zeros((int(sum(sizes)), len(basis)))
    start = 0
    for d, n in zip(cfg.dms, sizes, strict=True):
        if d.name == dm.name:
            out[start : start + n] = fit
        start += n
    return out
