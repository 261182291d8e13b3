"""Affine maps, mis-registration parameter conventions and the per-(WFS, plane) map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.optics.footprint import footprint
from morfeo_calib.optics.misregistration import (
    AffineMap,
    Misregistration,
    lenslet_to_plane,
    lenslet_to_pupil,
    pupil_to_plane,
)
from morfeo_calib.sensors.lenslets import LensletGrid


def test_affine_compose_inverse():
    a = AffineMap(((1.0, 2.0), (0.5, -1.0)), (0.3, -0.2))
    b = AffineMap(((0.0, -1.0), (1.0, 0.0)), (1.0, 2.0))
    p = np.array([[0.1, 0.2], [-3.0, 4.0]])
    np.testing.assert_allclose(a.compose(b)(p), a(b(p)))
    np.testing.assert_allclose(a.inverse()(a(p)), p, atol=1e-14)
    np.testing.assert_allclose(a.linear(p), a(p) - a.b)
    assert a.as_dict() == {"matrix": [[1.0, 2.0], [0.5, -1.0]], "offset": [0.3, -0.2]}


def test_parameter_conventions():
    e_x, e_y = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    # shift: the DM origin appears at (shift_x, shift_y)
    f = Misregistration(shift_x_m=0.2, shift_y_m=-0.1).dm_to_beam()
    np.testing.assert_allclose(f(np.zeros(2)), [0.2, -0.1])
    # rotation: positive from +x towards +y
    f = Misregistration(rotation_rad=math.pi / 2).dm_to_beam()
    np.testing.assert_allclose(f(e_x), e_y, atol=1e-15)
    # magnification m: scale 1 + m
    f = Misregistration(magnification=0.05).dm_to_beam()
    np.testing.assert_allclose(f(np.array([2.0, -1.0])), [2.1, -1.05])
    # anamorphosis 0: x stretched by 1 + a0, y by 1 − a0
    f = Misregistration(anamorphosis_0=0.1).dm_to_beam()
    np.testing.assert_allclose(f(e_x), [1.1, 0.0])
    np.testing.assert_allclose(f(e_y), [0.0, 0.9])
    # anamorphosis 45: +45° diagonal stretched by 1 + a45, −45° by 1 − a45
    f = Misregistration(anamorphosis_45=0.1).dm_to_beam()
    d1, d2 = np.array([1.0, 1.0]), np.array([1.0, -1.0])
    np.testing.assert_allclose(f(d1), 1.1 * d1)
    np.testing.assert_allclose(f(d2), 0.9 * d2)
    # order: stretch, then rotation, then shift
    m = Misregistration(0.3, 0.4, 0.2, 0.01, 0.02, -0.03)
    r = np.array([[math.cos(0.2), -math.sin(0.2)], [math.sin(0.2), math.cos(0.2)]])
    s = np.array([[1.01 + 0.02, -0.03], [-0.03, 1.01 - 0.02]])
    p = np.array([0.7, -1.3])
    np.testing.assert_allclose(m.dm_to_beam()(p), r @ s @ p + [0.3, 0.4])
    np.testing.assert_allclose(m.beam_to_dm()(m.dm_to_beam()(p)), p, atol=1e-14)
    assert Misregistration().is_identity and not m.is_identity
    assert Misregistration.parameter_names() == (
        "shift_x_m",
        "shift_y_m",
        "rotation_rad",
        "magnification",
        "anamorphosis_0",
        "anamorphosis_45",
    )


def test_cone_map_matches_footprint():
    th = (2e-4, -1e-4)
    m = pupil_to_plane(*th, 90e3, 10e3)
    fp = footprint(8.0, *th, 90e3, 10e3)
    np.testing.assert_allclose(m(np.zeros(2)), [fp.x, fp.y])
    edge = m(np.array([4.0, 0.0])) - m(np.zeros(2))
    assert 2 * edge[0] == pytest.approx(fp.diameter)
    # NGS: no compression
    assert pupil_to_plane(*th, math.inf, 10e3).a[0, 0] == 1.0


def test_lenslet_to_plane_composition():
    grid = LensletGrid(10, 8.0, math.radians(14.2))
    uu, vv = grid.centres_local()
    x, y = grid.to_pupil(uu, vv)
    lp = lenslet_to_pupil(grid)
    np.testing.assert_allclose(lp(np.stack([uu, vv], -1)), np.stack([x, y], -1), atol=1e-14)
    mis = Misregistration(0.1, 0.0, 0.01, 0.02)
    th = (1e-4, 2e-4)
    full = lenslet_to_plane(grid, *th, 1e5, 6500.0, mis)
    p = np.stack([uu, vv], -1)
    ref = mis.beam_to_dm()(pupil_to_plane(*th, 1e5, 6500.0)(lp(p)))
    np.testing.assert_allclose(full(p), ref, atol=1e-13)
    assert lenslet_to_plane(grid, *th, 1e5, 6500.0, Misregistration()) == lenslet_to_plane(
        grid, *th, 1e5, 6500.0
    )
