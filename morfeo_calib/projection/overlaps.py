"""Zonal overlap sums of the projection, by pupil tiles (dense GEMMs, no sparse products).

For directions ``d`` (weights ``w_d``) and pupil samples ``p`` (weights ``W_p``), each
plane (DM or layer, at distance ``h``) is seen through its zonal influence functions at
the shifted points ``p + θ_d h``: ``F_d[p, a] = g_a(p + θ_d h − x_a)`` [m/m]. The
projection (:mod:`.fitting`, zonal factorisation) needs

    S_DD = Σ_d w_d F_d^Dᵀ W F_d^D,   S_DL = Σ_d w_d F_d^Dᵀ W F_d^L     (actuator overlaps)
    u_d = F_d^Dᵀ W 1,   v_d = F_d^Lᵀ W 1                             (piston terms)

Every pixel sees about 50 actuators of every plane (the IF support at the sampling
tolerance), so the sums are genuinely sparse in the actuators but far too heavy for
sparse-matrix products (MORFEO: 160 080 pixels × 17 directions × 144 × 480 pairs). Here
the pupil is cut into square tiles; for a tile the influence samples of the actuators
that reach it are evaluated densely (a ``n_tile × n_cand`` block per plane, zero beyond
the support radius and below the tolerance, as in
:func:`~morfeo_calib.modes.influence.influence_matrix`) and the pixel sum is one GEMM
whose result is added into dense ``S`` at the candidates' indices. The overlaps are
equal to ``F_Dᵀ W F`` built from :func:`influence_matrix` to rounding (the tests' oracle).

Units: ``S`` [m² of OPD per (m of actuator)², summed over samples], ``u``, ``v`` the same
per actuator. Dense ``S_DL`` holds ``n_act,D × n_act,L`` float64 (MORFEO: 6849 × 38 255,
2.1 GB).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from morfeo_calib.modes.influence import DEFAULT_TOL, GaussianInfluence, Influence

#: Side of a square pupil tile, in pupil samples.
TILE_SAMPLES = 32


@dataclass(frozen=True)
class ZonalPlane:
    """One plane's zonal model as the overlaps need it (SI: positions [m], distance [m])."""

    positions: np.ndarray
    influence: Influence
    distance_m: float


@dataclass
class Overlaps:
    """The direction- and pixel-summed overlaps (module docstring)."""

    s_dd: np.ndarray  # (n_act,D, n_act,D)
    s_dl: np.ndarray  # (n_act,D, n_act,L)
    u: np.ndarray  # (n_act,D, n_dir)
    v: np.ndarray  # (n_act,L, n_dir)
    pixel_weight_sums: np.ndarray  # (n_dir,) 1ᵀ W_d 1


def tiles(points: np.ndarray, side_m: float) -> list[np.ndarray]:
    """Indices of ``points`` (n, 2) [m] grouped by square cells of ``side_m``, cells in
    row-major order of their lower-left corner and points in their input order."""
    cell = np.floor((points - points.min(axis=0)) / side_m).astype(np.int64)
    key = cell[:, 1] * (int(cell[:, 0].max()) + 1) + cell[:, 0]
    order = np.argsort(key, kind="stable")
    cuts = np.flatnonzero(np.diff(key[order])) + 1
    return np.split(order, cuts)


def _block(plane: ZonalPlane, pts: np.ndarray, cand: np.ndarray, tol: float) -> np.ndarray:
    """Influence samples (n_pts × n_cand) of the candidate actuators at ``pts`` [m]."""
    radius = plane.influence.support_radius(tol)
    pos = plane.positions[cand]
    dx = np.subtract(pts[:, 0, None], pos[None, :, 0])
    dy = np.subtract(pts[:, 1, None], pos[None, :, 1])
    r2 = dx * dx
    r2 += dy * dy
    if isinstance(plane.influence, GaussianInfluence):
        # GaussianInfluence.values is exp(−α |d|²): the same numbers from r2, without
        # the (n_pts, n_cand, 2) displacement array
        vals = np.exp(-plane.influence.alpha * r2)
    else:
        vals = plane.influence.values(np.stack([dx, dy], axis=-1), np.broadcast_to(cand, r2.shape))
    vals[(r2 > radius * radius) | (np.abs(vals) <= tol)] = 0.0
    return vals


def _offsets(planes: Sequence[ZonalPlane]) -> np.ndarray:
    return np.cumsum([0, *[len(p.positions) for p in planes]])


def zonal_overlaps(
    points: np.ndarray,
    pixel_weights: np.ndarray | Sequence[np.ndarray] | None,
    dms: Sequence[ZonalPlane],
    layers: Sequence[ZonalPlane],
    directions: np.ndarray,
    weights: np.ndarray,
    *,
    tol: float = DEFAULT_TOL,
    tile_samples: int = TILE_SAMPLES,
    spacing_m: float | None = None,
) -> Overlaps:
    """``S_DD``, ``S_DL``, ``u``, ``v`` over ``directions`` (n_dir, 2) [rad] with weights
    ``weights`` (module docstring). ``points`` (n, 2) [m] are pupil samples on a regular
    grid of ``spacing_m`` (inferred when ``None``); ``pixel_weights`` ``None`` (ones), one
    (n,) array, or one per direction."""
    points = np.asarray(points, dtype=float)
    directions = np.asarray(directions, dtype=float).reshape(-1, 2)
    w = np.asarray(weights, dtype=float)
    if len(w) != len(directions):
        raise ValueError(f"{len(directions)} directions given, {len(w)} weights")
    if spacing_m is None:
        xs = np.unique(points[:, 0])
        spacing_m = float(np.min(np.diff(xs))) if len(xs) > 1 else 1.0
    cells = tiles(points, tile_samples * spacing_m)
    half_diag = tile_samples * spacing_m / np.sqrt(2.0)
    od, ol = _offsets(dms), _offsets(layers)
    s_dd = np.zeros((od[-1], od[-1]))
    s_dl = np.zeros((od[-1], ol[-1]))
    u = np.zeros((od[-1], len(w)))
    v = np.zeros((ol[-1], len(w)))
    sums = np.zeros(len(w))
    trees = [cKDTree(p.positions) for p in (*dms, *layers)]
    centres = np.array([points[c].mean(axis=0) for c in cells])
    for k, (theta, wd) in enumerate(zip(directions, w, strict=True)):
        wp = _weights(pixel_weights, k, len(points))
        sums[k] = wp.sum()
        cands = [
            tree.query_ball_point(
                centres + theta * p.distance_m, p.influence.support_radius(tol) + half_diag
            )
            for tree, p in zip(trees, (*dms, *layers), strict=True)
        ]
        nd = len(dms)
        for t, idx in enumerate(cells):
            pts = points[idx]
            bd, id_ = _stack(dms, cands[:nd], t, pts, theta, od, tol)
            bl, il = _stack(layers, cands[nd:], t, pts, theta, ol, tol)
            wt = wp[idx]
            bdw = bd * (wd * wt)[:, None]
            add_block(s_dd, id_, id_, bdw.T @ bd)
            add_block(s_dl, id_, il, bdw.T @ bl)
            u[id_, k] += bd.T @ wt
            v[il, k] += bl.T @ wt
    return Overlaps(s_dd, s_dl, u, v, sums)


def add_block(s: np.ndarray, rows: np.ndarray, cols: np.ndarray, x: np.ndarray) -> None:
    """``s[rows × cols] += x`` in place, for distinct ``rows`` and ``cols`` and a
    C-contiguous ``s``: one flat fancy index (about ten times faster than ``np.ix_``
    indexing of the 2-D array for the tiles' blocks of a few hundred × a few thousand)."""
    if not s.flags.c_contiguous:
        raise ValueError("the overlap matrix must be C-contiguous")
    flat = s.reshape(-1)  # a view
    index = rows[:, None] * s.shape[1] + cols[None, :]
    flat[index.ravel()] += x.ravel()


def _stack(planes, cands, t, pts, theta, offsets, tol):
    """Dense samples of every plane's candidates on one tile, and their global indices."""
    blocks, index = [], []
    for j, p in enumerate(planes):
        cand = np.asarray(sorted(cands[j][t]), dtype=np.int64)
        if cand.size == 0:
            continue
        blocks.append(_block(p, pts + theta * p.distance_m, cand, tol))
        index.append(cand + offsets[j])
    if not blocks:
        return np.zeros((len(pts), 0)), np.zeros(0, dtype=np.int64)
    return np.hstack(blocks), np.concatenate(index)


def _weights(pixel_weights, d: int, n: int) -> np.ndarray:
    if pixel_weights is None:
        return np.ones(n)
    if isinstance(pixel_weights, np.ndarray) and pixel_weights.ndim == 1:
        return np.asarray(pixel_weights, dtype=float)
    return np.asarray(pixel_weights[d], dtype=float)
