"""Model flux of each subaperture: the exact illuminated fraction of the annular pupil.

The flux a lenslet collects is proportional to the area of the pupil imaged on it. With
the pupil image registered on the lenslets as :class:`~morfeo_calib.sensors.lenslets.
PupilImage` says (shift, magnification, anamorphosis; the lenslet rotation), subaperture
``(i, j)`` — a square of side ``d`` in the lenslet frame — looks at a parallelogram ``P``
of the pupil (the image of the square by the affine map lenslet → pupil). Its
illuminated fraction is

    ``f = area(P ∩ annulus) / area(P)``,  ``area(P ∩ annulus) = area(P ∩ D_R) − area(P ∩ D_r)``

for the annulus of outer radius ``R`` and inner (central obstruction) radius ``r``;
the spider vanes are subtracted on request (:func:`spider_area`, the same closed form on
the subaperture clipped to each vane). The area of a disc ``D`` (centred on the
optical axis) inside a convex polygon is evaluated in closed form as the sum over the
polygon's edges of the signed area of ``D ∩ triangle(0, a, b)``: each edge is cut where
it crosses the circle, a piece inside the circle contributes its triangle
``(a × b)/2``, a piece outside the circular sector ``R² · ∠(a, b)/2``. The result is
exact (to rounding) and continuously differentiable in the registration parameters,
which is what the least-squares pupil fit (:mod:`morfeo_calib.pupil.fit`) needs; the
midpoint sub-grid of :func:`~morfeo_calib.sensors.lenslets.illuminated_fraction` is an
independent check of it.
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid


def disc_polygon_area(vertices: np.ndarray, radius: float) -> np.ndarray:
    """Area [m²] of the disc of ``radius`` centred on the origin inside each polygon.

    ``vertices`` (..., k, 2): convex (or star-shaped about the origin's side) polygons,
    either orientation; returns shape (...).
    """
    a = np.asarray(vertices, dtype=float)
    b = np.roll(a, -1, axis=-2)
    d = b - a
    dd = np.einsum("...i,...i->...", d, d)
    ad = np.einsum("...i,...i->...", a, d)
    aa = np.einsum("...i,...i->...", a, a)
    r2 = radius * radius
    disc = ad * ad - dd * (aa - r2)
    root = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where((disc > 0) & (dd > 0), (-ad - root) / dd, 1.0)
        t2 = np.where((disc > 0) & (dd > 0), (-ad + root) / dd, 1.0)
    t1 = np.clip(t1, 0.0, 1.0)
    t2 = np.clip(t2, t1, 1.0)
    total = np.zeros(a.shape[:-1])
    for lo, hi in ((0.0, t1), (t1, t2), (t2, 1.0)):
        p = a + np.asarray(lo)[..., None] * d
        q = a + np.asarray(hi)[..., None] * d
        cross = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
        dot = np.einsum("...i,...i->...", p, q)
        mid = 0.5 * (p + q)
        inside = np.einsum("...i,...i->...", mid, mid) <= r2
        total += np.where(inside, 0.5 * cross, 0.5 * r2 * np.arctan2(cross, dot))
    signed = total.sum(axis=-1)
    orient = np.sign(_polygon_area(a))
    return orient * signed


def _polygon_area(v: np.ndarray) -> np.ndarray:
    """Signed (shoelace) area of polygons (..., k, 2): positive counter-clockwise."""
    w = np.roll(v, -1, axis=-2)
    return 0.5 * (v[..., 0] * w[..., 1] - v[..., 1] * w[..., 0]).sum(axis=-1)


def subaperture_polygons(grid: LensletGrid) -> np.ndarray:
    """Pupil-frame corners (n, n, 4, 2) [m] of every subaperture (counter-clockwise in
    the lenslet frame)."""
    uu, vv = grid.centres_local()
    h = 0.5 * grid.pitch
    du = np.array([-h, h, h, -h])
    dv = np.array([-h, -h, h, h])
    x, y = grid.to_pupil(uu[..., None] + du, vv[..., None] + dv)
    return np.stack([x, y], axis=-1)


def clip_half_plane(vertices: np.ndarray, normal: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Convex polygons (..., k, 2) clipped to ``normal · x ≤ offset`` (one Sutherland–Hodgman
    pass), as (..., 2k, 2) with repeated vertices (zero-length edges add no area); a
    polygon wholly outside becomes the origin repeated (zero area). ``normal`` (..., 2)
    and ``offset`` (...) broadcast against the polygons."""
    a = np.asarray(vertices, dtype=float)
    b = np.roll(a, -1, axis=-2)
    n = np.asarray(normal, dtype=float)[..., None, :]
    c = np.asarray(offset, dtype=float)[..., None]
    sa = np.einsum("...i,...i->...", a, n) - c
    sb = np.einsum("...i,...i->...", b, n) - c
    ina: np.ndarray = np.asarray(sa <= 0)
    inb: np.ndarray = np.asarray(sb <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ina != inb, sa / (sa - sb), 0.0)
    cut = a + t[..., None] * (b - a)
    cand = np.stack([a, cut], axis=-2).reshape(a.shape[:-2] + (2 * a.shape[-2], 2))
    keep: np.ndarray = np.stack([ina, ina != inb], axis=-1).reshape(
        a.shape[:-2] + (2 * a.shape[-2],)
    )
    k = keep.shape[-1]
    idx = np.where(keep, np.arange(k), -1)
    idx = np.maximum.accumulate(idx, axis=-1)
    first = np.argmax(keep, axis=-1)[..., None]
    idx = np.where(idx < 0, first, idx)
    out = np.take_along_axis(cand, idx[..., None], axis=-2)
    none = np.asarray(~keep.any(axis=-1))
    return np.where(none[..., None, None], 0.0, out)


def _annulus_area(poly: np.ndarray, pupil: PupilGeometry) -> np.ndarray:
    outer = disc_polygon_area(poly, pupil.radius)
    if pupil.inner_radius > 0:
        outer = outer - disc_polygon_area(poly, pupil.inner_radius)
    return outer


def spider_area(poly: np.ndarray, pupil: PupilGeometry) -> np.ndarray:
    """Area [m²] of the spider vanes inside the annulus and each convex polygon (..., k, 2).

    Vane ``k`` is the half strip ``along ≥ 0, |across| ≤ w/2`` of
    :class:`~morfeo_calib.optics.pupil.PupilGeometry`; each polygon is clipped to it
    (three half planes) and the annulus part of the clipped polygon is taken in closed
    form. Vanes overlap only within ``w / (2 sin(π/n))`` of the axis, inside any central
    obstruction larger than that (the ELT's), so their areas add.
    """
    if not (pupil.n_spiders and pupil.spider_width > 0):
        return np.zeros(poly.shape[:-2])
    half = 0.5 * pupil.spider_width
    ang = pupil.spider_angle + 2.0 * np.pi * np.arange(pupil.n_spiders) / pupil.n_spiders
    shape = (pupil.n_spiders,) + (1,) * (poly.ndim - 2)  # vanes on a leading axis
    e = np.stack([np.cos(ang), np.sin(ang)], axis=-1).reshape(shape + (2,))
    e_perp = np.stack([-e[..., 1], e[..., 0]], axis=-1)
    h = np.full(shape, half)
    q = clip_half_plane(np.broadcast_to(poly, shape[:1] + poly.shape), -e, np.zeros(shape))
    q = clip_half_plane(q, e_perp, h)
    q = clip_half_plane(q, -e_perp, h)
    return _annulus_area(q, pupil).sum(axis=0)


def annulus_fraction(grid: LensletGrid, pupil: PupilGeometry, spiders: bool = False) -> np.ndarray:
    """Exact fraction (n, n) of each subaperture's area inside the annulus (module
    docstring), less the spider vanes when ``spiders``."""
    poly = subaperture_polygons(grid)
    area = np.abs(_polygon_area(poly))
    lit = _annulus_area(poly, pupil)
    if spiders:
        lit = lit - spider_area(poly, pupil)
    return lit / area
