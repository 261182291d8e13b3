"""Geometric Shack-Hartmann model: the mean wavefront gradient over each subaperture.

**Slope definition.** The slope of a subaperture is the OPD gradient averaged over its
illuminated part Ω, in radians (OPD [m] per metre in the pupil plane), measured along
the axes of the lenslet frame ``(u, v)`` (x slope = ∂/∂u, y slope = ∂/∂v; for an
unrotated lenslet array these are pupil x = axis 1 and y = axis 0). Per WFS the slope
vector holds all x slopes, then all y slopes, over the valid subapertures in row-major
order of the lenslet grid (DESIGN.md).

**Exact evaluation by the divergence theorem.** ``∫_Ω ∂φ/∂u = ∮_∂Ω φ n_u ds``, so the
mean gradient is a signed sum of line integrals of the phase along the boundary of Ω.
The phase on the pupil is the plane's surface seen through one affine map
(lenslet frame → plane frame, :func:`morfeo_calib.optics.misregistration.lenslet_to_plane`),
so each boundary edge is a straight segment in the plane, and for a Gaussian influence
function the line integral is an erf expression
(:meth:`morfeo_calib.modes.influence.GaussianInfluence.segment_integrals`). A fully
illuminated subaperture has four edges: ``mean ∂φ/∂u = (∫_right φ dv − ∫_left φ dv)/d²``.

**Partially illuminated subapertures.** Ω is the set of cells of an ``s × s`` sub-grid of
the subaperture whose centres the pupil transmits (the midpoint rule of the
valid-subaperture selection, :func:`morfeo_calib.sensors.lenslets.illuminated_fraction`).
The mean gradient over this staircase domain is evaluated *exactly*, by the same
divergence theorem on the boundary of the union of lit cells: interior cell edges cancel,
and the remaining boundary edges are merged into maximal straight runs. This is the
limit of sub-grid quadrature of the gradient with infinitely many points per cell: the
phase is never sampled, only the domain is discretised (error O(cell size) on the
boundary position, shrinking with ``s``). A fully lit subaperture yields exactly its
four edges, so one mechanism serves both cases.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from morfeo_calib.modes.influence import DEFAULT_TOL, Influence
from morfeo_calib.optics.misregistration import AffineMap
from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid


def default_oversampling(n_subap: int) -> int:
    """Sub-grid size ``s``: 16 per subaperture, and at least 256 across the pupil."""
    return max(16, math.ceil(256 / n_subap))


@dataclass(frozen=True, eq=False)
class SubapertureSegments:
    """Boundary runs of the illuminated part of every valid subaperture (lenslet frame).

    Segment ``k`` starts at ``start[k]`` [m], runs along ``vector[k]`` [m] and adds
    ``weight[k] · ∫_0^1 φ(start + t·vector) dt`` to slope row ``row[k]``; ``weight`` is
    ``± length / area`` [1/m] (sign of the outward normal).
    """

    valid: np.ndarray  # (n, n) bool, the valid-subaperture map
    index: np.ndarray  # (n_valid, 2) (row i, column j) of each valid subaperture
    centres: np.ndarray  # (n_valid, 2) subaperture centres, lenslet frame [m]
    area: np.ndarray  # (n_valid,) illuminated area [m²]
    centroid: np.ndarray  # (n_valid, 2) centroid of the illuminated part, lenslet frame [m]
    fully_lit: np.ndarray  # (n_valid,) bool
    oversampling: int
    start: np.ndarray
    vector: np.ndarray
    row: np.ndarray
    weight: np.ndarray

    @property
    def n_valid(self) -> int:
        return len(self.index)

    @property
    def n_slopes(self) -> int:
        return 2 * len(self.index)


def _runs(lines: np.ndarray) -> tuple[np.ndarray, ...]:
    """Maximal runs of equal non-zero values along the last axis of ``lines``.

    Returns ``(*leading indices, first, last, value)`` of every run.
    """
    zero = np.zeros(lines.shape[:-1] + (1,), dtype=lines.dtype)
    prev = np.concatenate([zero, lines[..., :-1]], axis=-1)
    nxt = np.concatenate([lines[..., 1:], zero], axis=-1)
    nz = lines != 0
    starts = np.nonzero(nz & (lines != prev))
    ends = np.nonzero(nz & (lines != nxt))
    return (*starts[:-1], starts[-1], ends[-1], lines[starts])


def subaperture_segments(
    grid: LensletGrid,
    pupil: PupilGeometry,
    valid: np.ndarray,
    oversampling: int | None = None,
) -> SubapertureSegments:
    """Boundary segments of the lit sub-grid cells of each valid subaperture."""
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (grid.n, grid.n):
        raise ValueError(f"valid map {valid.shape} does not match the {grid.n}×{grid.n} grid")
    s = default_oversampling(grid.n) if oversampling is None else int(oversampling)
    d = grid.pitch
    h = d / s
    ii, jj = np.nonzero(valid)  # row-major order
    uu, vv = grid.centres_local()
    uc, vc = uu[ii, jj], vv[ii, jj]
    off = ((np.arange(s) + 0.5) / s - 0.5) * d
    u = uc[:, None, None] + off[None, None, :]  # cells [p, i (along v), j (along u)]
    v = vc[:, None, None] + off[None, :, None]
    lit = pupil.transmission(*grid.to_pupil(u, v))
    n_lit = lit.sum(axis=(1, 2))
    if np.any(n_lit == 0):
        raise ValueError("a valid subaperture has no illuminated cell; raise the oversampling")
    area = n_lit * h * h
    cu = (lit * u).sum(axis=(1, 2)) / n_lit
    cv = (lit * v).sum(axis=(1, 2)) / n_lit
    u0, v0 = uc - 0.5 * d, vc - 0.5 * d
    n_valid = len(ii)
    m = lit.astype(np.int8)

    # ∂/∂u: vertical boundary edges at u = u0 + jb·h; +1 = lit on the left (normal +u).
    mu = np.pad(m, ((0, 0), (0, 0), (1, 1)))
    sx = mu[:, :, :-1] - mu[:, :, 1:]  # [p, i, jb]
    p, jb, i0, i1, sign = _runs(sx.transpose(0, 2, 1))  # runs along i
    start_x = np.column_stack([u0[p] + jb * h, v0[p] + i0 * h])
    len_x = (i1 - i0 + 1) * h
    vec_x = np.column_stack([np.zeros_like(len_x), len_x])
    w_x = sign * len_x / area[p]
    row_x = p

    # ∂/∂v: horizontal boundary edges at v = v0 + ib·h; +1 = lit below (normal +v).
    mv = np.pad(m, ((0, 0), (1, 1), (0, 0)))
    sy = mv[:, :-1, :] - mv[:, 1:, :]  # [p, ib, j]
    q, ib, j0, j1, sgn = _runs(sy)  # runs along j
    start_y = np.column_stack([u0[q] + j0 * h, v0[q] + ib * h])
    len_y = (j1 - j0 + 1) * h
    vec_y = np.column_stack([len_y, np.zeros_like(len_y)])
    w_y = sgn * len_y / area[q]
    row_y = n_valid + q

    return SubapertureSegments(
        valid=valid,
        index=np.column_stack([ii, jj]),
        centres=np.column_stack([uc, vc]),
        area=area,
        centroid=np.column_stack([cu, cv]),
        fully_lit=n_lit == s * s,
        oversampling=s,
        start=np.concatenate([start_x, start_y]),
        vector=np.concatenate([vec_x, vec_y]),
        row=np.concatenate([row_x, row_y]),
        weight=np.concatenate([w_x, w_y]).astype(float),
    )


def zonal_interaction_matrix(
    segments: SubapertureSegments,
    plane_map: AffineMap,
    positions: np.ndarray,
    influence: Influence,
    tol: float = DEFAULT_TOL,
) -> sparse.csr_matrix:
    """``D[slope, actuator]`` [rad per m of command] of one WFS on one plane (CSR).

    ``plane_map`` maps the lenslet frame to the plane frame of ``positions`` (n_act, 2);
    pairs whose segment stays farther than the IF support radius (value < ``tol``) from
    the actuator are dropped.
    """
    positions = np.asarray(positions, dtype=float)
    q0 = plane_map(segments.start)
    e = plane_map.linear(segments.vector)
    half = 0.5 * np.hypot(e[:, 0], e[:, 1])
    lists = cKDTree(positions).query_ball_point(
        q0 + 0.5 * e, influence.support_radius(tol) + half, return_sorted=False
    )
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    act = np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=int(counts.sum()))
    seg = np.repeat(np.arange(len(lists)), counts)
    j = influence.segment_integrals(q0[seg] - positions[act], e[seg], act)
    keep = np.abs(j) > tol
    seg, act, j = seg[keep], act[keep], j[keep]
    return sparse.csr_matrix(
        (segments.weight[seg] * j, (segments.row[seg], act)),
        shape=(segments.n_slopes, len(positions)),
    )


def slopes_from_phase(
    segments: SubapertureSegments,
    plane_map: AffineMap,
    phase: Callable[[np.ndarray], np.ndarray],
    order: int = 16,
) -> np.ndarray:
    """Geometric slopes [rad] of an arbitrary plane OPD ``phase(points (n, 2)) -> (n,)`` [m].

    The same boundary segments as :func:`zonal_interaction_matrix`, each line integral by
    Gauss–Legendre quadrature of ``order`` nodes (exact for polynomials of degree
    ``< 2·order``).
    """
    xg, wg = np.polynomial.legendre.leggauss(order)
    t = 0.5 * (xg + 1.0)
    q0 = plane_map(segments.start)
    e = plane_map.linear(segments.vector)
    pts = q0[:, None, :] + t[None, :, None] * e[:, None, :]
    vals = np.asarray(phase(pts.reshape(-1, 2)), dtype=float).reshape(len(q0), order)
    line = vals @ (0.5 * wg)
    return np.bincount(segments.row, weights=segments.weight * line, minlength=segments.n_slopes)
