"""The pupil image on the lenslets (PupilImage): convention, inverse, identity."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.optics.misregistration import lenslet_to_pupil
from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import (
    LensletGrid,
    PupilImage,
    illuminated_fraction,
    valid_subapertures,
)

IMG = PupilImage(0.3, -0.2, 0.02, 0.01, -0.015)


def test_identity_is_the_bare_rotation_bit_for_bit():
    g = LensletGrid(10, 8.0, 0.3)
    u, v = g.centres_local()
    c, s = np.cos(0.3), np.sin(0.3)
    x, y = g.to_pupil(u, v)
    assert np.array_equal(x, c * u - s * v) and np.array_equal(y, s * u + c * v)


def test_pupil_centre_is_imaged_at_the_shift_in_subapertures():
    g = LensletGrid(10, 8.0, 0.4, IMG)
    u, v = g.from_pupil(np.array(0.0), np.array(0.0))
    assert (u, v) == pytest.approx((0.3 * 0.8, -0.2 * 0.8), abs=1e-15)


def test_from_pupil_inverts_to_pupil_and_matches_the_affine_map():
    g = LensletGrid(10, 8.0, -0.2, IMG)
    u, v = g.centres_local()
    x, y = g.to_pupil(u, v)
    u2, v2 = g.from_pupil(x, y)
    assert np.allclose(u2, u, atol=1e-13) and np.allclose(v2, v, atol=1e-13)
    amap = lenslet_to_pupil(g)
    q = amap(np.stack([u.ravel(), v.ravel()], axis=1))
    assert np.allclose(q[:, 0], x.ravel(), atol=1e-13)
    assert np.allclose(q[:, 1], y.ravel(), atol=1e-13)


def test_magnification_scales_the_image():
    """A pupil image 1 + m times larger: the pupil point at radius r is imaged at
    (1 + m) r on the lenslets (no rotation, no shift)."""
    g = LensletGrid(10, 8.0, 0.0, PupilImage(magnification=0.05))
    u, v = g.from_pupil(np.array(3.0), np.array(-1.0))
    assert (u, v) == pytest.approx((3.15, -1.05), rel=1e-14)


def test_anamorphosis_stretches_along_the_lenslet_axes():
    g = LensletGrid(10, 8.0, 0.0, PupilImage(anamorphosis_0=0.1))
    assert g.from_pupil(np.array(1.0), np.array(1.0)) == pytest.approx((1.1, 0.9))
    g45 = LensletGrid(10, 8.0, 0.0, PupilImage(anamorphosis_45=0.1))
    u, v = g45.from_pupil(np.array(1.0), np.array(1.0))  # the +45° diagonal: × 1.1
    assert (u, v) == pytest.approx((1.1, 1.1))


def test_an_integer_shift_moves_the_illumination_by_whole_lenslets():
    """Shift of one subaperture along +u: lenslet (i, j + 1) sees what (i, j) saw."""
    pup = PupilGeometry(8.0, 0.283, 6, 0.1)
    nominal = illuminated_fraction(LensletGrid(10, 8.0), pup)
    shifted = illuminated_fraction(LensletGrid(10, 8.0, 0.0, PupilImage(shift_x=1.0)), pup)
    assert np.allclose(shifted[:, 1:], nominal[:, :-1], atol=1e-12)
    assert np.allclose(shifted[:, 0], 0.0)
    valid = valid_subapertures(LensletGrid(10, 8.0, 0.0, PupilImage(shift_y=-1.0)), pup)
    assert np.array_equal(valid[:-1], valid_subapertures(LensletGrid(10, 8.0), pup)[1:])
