"""The closed-form illuminated fraction (sensors/pupil_flux) against independent truths:
analytic areas, a chord-length quadrature of a shifted disc on a square grid, and the
midpoint sub-grid of the valid-subaperture selection (a second numerical method)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid, PupilImage, illuminated_fraction
from morfeo_calib.sensors.pupil_flux import annulus_fraction, disc_polygon_area


def _square(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def test_disc_polygon_area_analytic_cases():
    r = 1.3
    assert disc_polygon_area(_square(-2, 2, -2, 2), r) == pytest.approx(math.pi * r * r)
    assert disc_polygon_area(_square(-0.5, 0.5, -0.4, 0.4), r) == pytest.approx(0.8)
    # circular segment beyond x = c: r² acos(c/r) − c √(r² − c²)
    c = 0.45
    seg = r * r * math.acos(c / r) - c * math.sqrt(r * r - c * c)
    assert disc_polygon_area(_square(c, 3, -3, 3), r) == pytest.approx(seg, rel=1e-12)
    # either orientation
    assert disc_polygon_area(_square(c, 3, -3, 3)[::-1], r) == pytest.approx(seg, rel=1e-12)
    assert disc_polygon_area(_square(2, 3, 2, 3), r) == pytest.approx(0.0, abs=1e-15)


def _disc_rectangle_quad(cx, cy, r, x0, x1, y0, y1):
    """Area of the disc (centre (cx, cy), radius r) ∩ [x0, x1] × [y0, y1] by quadrature of
    the chord length along x (independent of the polygon–circle algorithm)."""

    def chord(x):
        h2 = r * r - (x - cx) ** 2
        if h2 <= 0:
            return 0.0
        h = math.sqrt(h2)
        return max(0.0, min(y1, cy + h) - max(y0, cy - h))

    # the chord's kinks: the disc's ends, and where the circle crosses y = y0 or y = y1
    kinks = [cx - r, cx + r]
    for y in (y0, y1):
        if abs(y - cy) < r:
            w = math.sqrt(r * r - (y - cy) ** 2)
            kinks += [cx - w, cx + w]
    pts = sorted(p for p in kinks if x0 < p < x1)
    return quad(chord, x0, x1, points=pts or None, epsabs=1e-13, epsrel=1e-12, limit=200)[0]


def test_shifted_disc_on_a_square_grid_matches_quadrature():
    """A disc imaged 0.3 subaperture off along u and −0.17 along v (no rotation, no
    obstruction): each lenslet's fraction equals the chord-length quadrature."""
    n, d_tel = 8, 8.0
    pitch = d_tel / n
    img = PupilImage(shift_x=0.3, shift_y=-0.17)
    frac = annulus_fraction(LensletGrid(n, d_tel, 0.0, img), PupilGeometry(d_tel))
    # in the lenslet frame the pupil is the disc of radius D/2 centred at pitch·shift
    cx, cy = 0.3 * pitch, -0.17 * pitch
    uu, vv = LensletGrid(n, d_tel).centres_local()
    for i in range(n):
        for j in range(n):
            x0, y0 = uu[i, j] - pitch / 2, vv[i, j] - pitch / 2
            ref = _disc_rectangle_quad(cx, cy, d_tel / 2, x0, x0 + pitch, y0, y0 + pitch)
            assert frac[i, j] == pytest.approx(ref / pitch**2, abs=1e-9), (i, j)


@pytest.mark.parametrize(
    "image", [PupilImage(), PupilImage(0.3, -0.2, 0.02, 0.01, -0.015), PupilImage(-0.45, 0.3)]
)
def test_annulus_with_spiders_matches_the_midpoint_subgrid(image):
    """With obstruction, six spiders, a lenslet rotation and a registered image: the
    closed form agrees with the 400² midpoint sub-grid to its O(1/400) error (an edge
    crossing a lenslet shifts by at most half a cell: ≲ 1/400 of its area)."""
    pup = PupilGeometry(8.0, 0.283, 6, 0.1, 0.2)
    g = LensletGrid(10, 8.0, 0.11, image)
    exact = annulus_fraction(g, pup, spiders=True)
    sampled = illuminated_fraction(g, pup, 400)
    assert np.abs(exact - sampled).max() < 2.5e-4
    # without the spiders the model misses up to one vane's width: 0.1/0.8 of a lenslet
    assert np.abs(annulus_fraction(g, pup) - sampled).max() > 0.1


def test_fraction_is_smooth_in_the_shift():
    """Central differences at two steps agree: the fit's Jacobian is well defined."""
    pup = PupilGeometry(7.0, 0.283, 6, 0.1)  # smaller than the 8 m array: no light lost

    def f(s):
        return annulus_fraction(LensletGrid(10, 8.0, 0.1, PupilImage(shift_x=s)), pup, True)

    d1 = (f(0.3 + 1e-4) - f(0.3 - 1e-4)) / 2e-4
    d2 = (f(0.3 + 1e-6) - f(0.3 - 1e-6)) / 2e-6
    assert np.abs(d1 - d2).max() < 1e-4
    # flux conservation: the total lit area of a pupil entirely on the lenslets is fixed
    assert f(0.3).sum() == pytest.approx(f(0.0).sum(), rel=1e-12)
