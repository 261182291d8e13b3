"""Subaperture boundary segments and the closed-form Gaussian response.

The independent truth is 2-D Gauss–Legendre quadrature of the analytic gradient of the
Gaussian over each subaperture (or over each lit cell of a partially lit one).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.interaction.shack_hartmann import (
    default_oversampling,
    slopes_from_phase,
    subaperture_segments,
    zonal_interaction_matrix,
)
from morfeo_calib.modes.influence import GaussianInfluence
from morfeo_calib.optics.grids import square_grid_positions
from morfeo_calib.optics.misregistration import Misregistration, lenslet_to_plane
from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid, illuminated_fraction, valid_subapertures

PUPIL = PupilGeometry(8.0, 0.283, 6, 0.1)


def _gl_mean_gradient(corners_uv, d, amap, a, g, order=40):
    """Mean (∂/∂u, ∂/∂v) of g(amap(u, v) − a) over squares of side d (lower-left corners)."""
    xg, wg = np.polynomial.legendre.leggauss(order)
    t = 0.5 * (xg + 1.0) * d
    w = 0.5 * wg
    uu, vv = np.meshgrid(t, t)
    ww = np.outer(w, w)
    pts = np.stack([corners_uv[:, 0, None, None] + uu, corners_uv[:, 1, None, None] + vv], -1)
    q = amap(pts) - a
    grad_q = -2.0 * g.alpha * q * g.values(q)[..., None]  # ∇_q g
    grad_uv = grad_q @ amap.a  # chain rule: ∂g/∂u = ∇_q g · ∂q/∂u
    return np.einsum("pijk,ij->pk", grad_uv, ww)


def test_segments_order_area_and_full_subapertures():
    grid = LensletGrid(10, 8.0, math.radians(6.2))
    valid = valid_subapertures(grid, PUPIL)
    seg = subaperture_segments(grid, PUPIL, valid)
    ii, jj = np.nonzero(valid)
    np.testing.assert_array_equal(seg.index, np.column_stack([ii, jj]))
    assert seg.oversampling == default_oversampling(10) == 26
    assert default_oversampling(68) == 16 and default_oversampling(1) == 256
    # illuminated area = midpoint-rule fraction on the same sub-grid
    frac = illuminated_fraction(grid, PUPIL, seg.oversampling)[ii, jj]
    np.testing.assert_allclose(seg.area, frac * grid.pitch**2, rtol=1e-12)
    assert np.all(seg.fully_lit == (frac == 1.0))
    # a fully lit subaperture contributes exactly its four edges, weights ±1/d
    full = np.nonzero(seg.fully_lit)[0]
    for r in full[:5]:
        rows = (seg.row == r) | (seg.row == seg.n_valid + r)
        assert rows.sum() == 4
        inv_d = 1.0 / grid.pitch
        np.testing.assert_allclose(np.sort(seg.weight[rows]), [-inv_d, -inv_d, inv_d, inv_d])
    # x rows then y rows, covering every valid subaperture
    assert set(seg.row) == set(range(seg.n_slopes))


@pytest.mark.parametrize(
    "rotation_deg, theta, rng_m, dist, mis",
    [
        (0.0, (0.0, 0.0), math.inf, 0.0, None),
        (14.2, (1.5e-4, -1.0e-4), 9e4, 1.0e4, None),
        (-6.2, (0.0, 2e-4), 1.1e5, 600.0, Misregistration(0.11, -0.05, 0.02, 0.03, 0.01, -0.015)),
    ],
)
def test_closed_form_equals_gauss_legendre_on_full_subapertures(
    rotation_deg, theta, rng_m, dist, mis
):
    """ACCEPTANCE: closed form vs 2-D Gauss–Legendre of the analytic gradient, ≤ 1e-6."""
    grid = LensletGrid(10, 8.0, math.radians(rotation_deg))
    valid = valid_subapertures(grid, PUPIL)
    seg = subaperture_segments(grid, PUPIL, valid)
    g = GaussianInfluence(0.8, 0.3)
    pos = square_grid_positions(6.0, 0.8) + np.array(theta) * dist
    amap = lenslet_to_plane(grid, *theta, rng_m, dist, mis)
    d = zonal_interaction_matrix(seg, amap, pos, g).toarray()
    full = np.nonzero(seg.fully_lit)[0]
    corners = seg.centres[full] - 0.5 * grid.pitch
    worst = 0.0
    for k in range(len(pos)):
        ref = _gl_mean_gradient(corners, grid.pitch, amap, pos[k], g)
        got = np.column_stack([d[full, k], d[seg.n_valid + full, k]])
        scale = np.abs(ref).max()
        if scale < 1e-3:
            continue
        worst = max(worst, np.abs(got - ref).max() / scale)
    assert worst <= 1e-6, worst
    # and per entry, on the entries that matter (≥ 1 % of the largest response)
    big = np.abs(d[np.concatenate([full, seg.n_valid + full])]) > 0.01 * np.abs(d).max()
    assert big.sum() > 100


def test_partially_lit_subapertures_are_exact_on_the_staircase_domain():
    grid = LensletGrid(6, 8.0, math.radians(10.0))
    valid = valid_subapertures(grid, PUPIL, threshold=0.2)
    s = 6
    seg = subaperture_segments(grid, PUPIL, valid, oversampling=s)
    g = GaussianInfluence(1.3, 0.3)
    pos = square_grid_positions(4.6, 1.3)
    amap = lenslet_to_plane(grid, 1e-4, 0.0, 9e4, 5e3)
    d = zonal_interaction_matrix(seg, amap, pos, g).toarray()
    partial = np.nonzero(~seg.fully_lit)[0]
    assert len(partial) > 5
    h = grid.pitch / s
    off = ((np.arange(s) + 0.5) / s - 0.5) * grid.pitch
    # dropped pairs (IF < 1e-10 along the whole edge) bound the difference
    atol = 1e-9 * np.abs(d).max()
    for r in partial:
        uc, vc = seg.centres[r]
        uu, vv = np.meshgrid(uc + off, vc + off)
        lit = PUPIL.transmission(*grid.to_pupil(uu, vv))
        corners = np.column_stack([uu[lit] - h / 2, vv[lit] - h / 2])
        for k in (0, len(pos) // 3, len(pos) // 2):
            cells = _gl_mean_gradient(corners, h, amap, pos[k], g, order=12)
            ref = cells.sum(axis=0) * h * h / seg.area[r]
            np.testing.assert_allclose([d[r, k], d[seg.n_valid + r, k]], ref, rtol=0, atol=atol)


def test_generic_phase_integrator_agrees_with_closed_form():
    grid = LensletGrid(8, 8.0, 0.1)
    valid = valid_subapertures(grid, PUPIL)
    seg = subaperture_segments(grid, PUPIL, valid)
    g = GaussianInfluence(1.0, 0.2)
    pos = square_grid_positions(4.5, 1.0)
    amap = lenslet_to_plane(grid, 0.0, 0.0, math.inf, 0.0, Misregistration(magnification=0.04))
    d = zonal_interaction_matrix(seg, amap, pos, g)
    c = np.random.default_rng(2).standard_normal(len(pos))
    s = slopes_from_phase(seg, amap, lambda q: g.values(q[:, None, :] - pos[None]) @ c, order=32)
    np.testing.assert_allclose(d @ c, s, rtol=0, atol=1e-10 * np.abs(s).max())
