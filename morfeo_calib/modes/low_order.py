"""Named low-order modes of one plane, as OPD maps and as least-squares DM commands.

Each named mode is a Noll Zernike (:mod:`morfeo_calib.modes.zernike`) on a disc of
radius ``R`` (the plane's meta-pupil radius): 1 m of coefficient is 1 m RMS of OPD over
the full disc of radius ``R`` (Noll normalisation). ``tip`` = Z2 ∝ x, ``tilt`` = Z3 ∝ y,
``focus`` = Z4, ``astig45`` = Z5 ∝ 2xy, ``astig0`` = Z6 ∝ x² − y² (x along array axis 1).
Combinations across altitudes (plate-scale modes) are not defined here.

Command vectors are the least-squares fits (commands [m] per m of coefficient) of the
mode by the plane's influence functions over an area-weighted regular sampling of its
(annular) meta-pupil: ``c = (FᵀWF + εI)⁻¹ FᵀW z`` with ``F`` the sampled IFs, ``W`` the
sample weights and ``ε`` a tiny relative Tikhonov term for edge actuators that barely
touch the sampled area.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from scipy import sparse
from scipy.spatial import cKDTree

from morfeo_calib.modes.influence import Influence, influence_matrix
from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.optics.pupil import PupilGeometry, pixel_centres

LOW_ORDER_NOLL: dict[str, int] = {"tip": 2, "tilt": 3, "focus": 4, "astig45": 5, "astig0": 6}


def low_order_opd(name: str, x: np.ndarray, y: np.ndarray, radius: float) -> np.ndarray:
    """OPD [m] of 1 m of the named mode at points (x, y) [m] (disc of ``radius`` [m])."""
    try:
        j = LOW_ORDER_NOLL[name]
    except KeyError:
        known = sorted(LOW_ORDER_NOLL)
        raise ValueError(f"unknown low-order mode {name!r}; known: {known}") from None
    return zernike_basis([j], x, y, radius)[..., 0]


def plane_grid_samples(
    diameter: float, inner_diameter: float, spacing: float, supersampling: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Area-weighted regular samples of an annulus (a meta-pupil).

    Returns ``(points (N, 2) [m], weights (N,), index (N, 2), n)``: the grid has
    ``n = ceil(diameter / spacing) + 1`` pixel centres of step ``spacing`` [m] per side
    (:func:`~morfeo_calib.optics.pupil.pixel_centres`); a pixel's weight is the fraction
    of its area inside the annulus (midpoint rule on ``supersampling``² sub-pixels of
    :meth:`~morfeo_calib.optics.pupil.PupilGeometry.transmission`), pixels of weight 0
    are dropped, and ``index`` holds each kept pixel's (row, column), row-major. Sums
    ``Σ w f(p) / Σ w`` are then means over the annulus with boundary errors of second
    order in ``spacing``.
    """
    n = max(2, int(np.ceil(diameter / spacing)) + 1)
    c, _ = pixel_centres(n, n * spacing)
    ring = PupilGeometry(diameter, inner_diameter / diameter)
    sub = ((np.arange(supersampling) + 0.5) / supersampling - 0.5) * spacing
    xx = c[None, :, None, None] + sub[None, None, None, :]
    yy = c[:, None, None, None] + sub[None, None, :, None]
    frac = ring.transmission(xx, yy).mean(axis=(2, 3))
    rows, cols = np.nonzero(frac > 0)
    pts = np.column_stack([c[cols], c[rows]])
    return pts, frac[rows, cols], np.column_stack([rows, cols]), n


def default_spacing(positions: np.ndarray, influence: Influence, fraction: float = 0.25) -> float:
    """Sampling step [m]: ``fraction`` of the Gaussian pitch (or of the median spacing)."""
    pitch = getattr(influence, "pitch", None)
    if pitch is None:
        d, _ = cKDTree(positions).query(positions, k=2)
        pitch = float(np.median(d[:, 1]))
    return fraction * pitch


def fit_commands(
    f: sparse.spmatrix,
    opd: np.ndarray,
    weights: np.ndarray | None = None,
    regularisation: float = 1e-10,
) -> np.ndarray:
    """Weighted least-squares commands (n_act, k) reproducing ``opd`` (n_points, k).

    ``f`` is the sparse (n_points × n_act) matrix of :func:`influence_matrix`, ``weights``
    the sample weights (default 1).
    """
    fw = f if weights is None else sparse.diags(weights) @ f
    g = (f.T @ fw).toarray()
    g[np.diag_indices_from(g)] += regularisation * np.trace(g) / len(g)
    rhs = np.asarray(fw.T @ opd)
    return sla.cho_solve(sla.cho_factor(g, lower=True), rhs)


def low_order_commands(
    names: list[str] | tuple[str, ...],
    positions: np.ndarray,
    influence: Influence,
    diameter: float,
    inner_diameter: float = 0.0,
    spacing: float | None = None,
) -> np.ndarray:
    """DM commands (n_act, len(names)) [m per m RMS] fitting the named modes on the plane.

    The modes are defined on the disc of the meta-pupil ``diameter`` [m] and fitted over
    the annulus ``inner_diameter`` … ``diameter``.
    """
    positions = np.asarray(positions, dtype=float)
    h = default_spacing(positions, influence) if spacing is None else spacing
    pts, w, _, _ = plane_grid_samples(diameter, inner_diameter, h)
    z = np.column_stack([low_order_opd(n, pts[:, 0], pts[:, 1], 0.5 * diameter) for n in names])
    return fit_commands(influence_matrix(positions, influence, pts), z, w)
