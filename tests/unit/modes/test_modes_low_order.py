"""Named low-order modes: analytic forms and least-squares DM commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.modes.influence import GaussianInfluence, influence_matrix
from morfeo_calib.modes.low_order import (
    LOW_ORDER_NOLL,
    low_order_commands,
    low_order_opd,
    plane_grid_samples,
)
from morfeo_calib.optics.grids import square_grid_positions


def test_named_modes_are_noll_zernikes():
    x, y, r = np.array([1.0, -0.5]), np.array([0.25, 2.0]), 4.0
    np.testing.assert_allclose(low_order_opd("tip", x, y, r), 2 * x / r)
    np.testing.assert_allclose(low_order_opd("tilt", x, y, r), 2 * y / r)
    rho2 = (x**2 + y**2) / r**2
    np.testing.assert_allclose(low_order_opd("focus", x, y, r), math.sqrt(3) * (2 * rho2 - 1))
    np.testing.assert_allclose(low_order_opd("astig45", x, y, r), math.sqrt(6) * 2 * x * y / r**2)
    np.testing.assert_allclose(
        low_order_opd("astig0", x, y, r), math.sqrt(6) * (x**2 - y**2) / r**2
    )
    assert LOW_ORDER_NOLL == {"tip": 2, "tilt": 3, "focus": 4, "astig45": 5, "astig0": 6}
    with pytest.raises(ValueError, match="unknown"):
        low_order_opd("coma", x, y, r)


def test_least_squares_commands_reproduce_the_modes():
    # actuators also behind the obstruction, so that focus's constant term is fitted there
    pos = square_grid_positions(4.5, 0.4)
    g = GaussianInfluence(0.4, 0.3)
    names = ["tip", "tilt", "focus", "astig45", "astig0"]
    c = low_order_commands(names, pos, g, 8.0, 1.6)
    pts, w, _, _ = plane_grid_samples(8.0, 1.6, 0.1)
    w = w / w.sum()
    s = np.asarray(influence_matrix(pos, g, pts) @ c)
    for k, n in enumerate(names):
        z = low_order_opd(n, pts[:, 0], pts[:, 1], 4.0)
        resid = np.sqrt(w @ (s[:, k] - z) ** 2) / np.sqrt(w @ z**2)
        assert resid < 5e-3, (n, resid)


def test_area_weights_measure_the_annulus():
    pts, w, index, n = plane_grid_samples(10.0, 3.0, 0.1)
    assert w.sum() * 0.01 == pytest.approx(math.pi / 4 * (10.0**2 - 3.0**2), rel=1e-4)
    assert np.all((w > 0) & (w <= 1))
    c = (np.arange(n) - 0.5 * (n - 1)) * 0.1
    np.testing.assert_allclose(pts, np.column_stack([c[index[:, 1]], c[index[:, 0]]]))
