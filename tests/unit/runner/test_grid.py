"""Runner grids: bilinear interpolation weights and bounding grids."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.runner.grid import Grid2D, bounding_grid


def test_bilinear_is_exact_on_bilinear_functions():
    g = Grid2D(-1.0, -0.5, 0.1, (12, 21))
    xx, yy = g.coordinates()
    f = 0.3 + 2.0 * xx - 1.5 * yy + 0.7 * xx * yy
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, 300)
    y = rng.uniform(-0.5, 0.6, 300)
    m = g.bilinear(x, y)
    assert m.shape == (300, g.size)
    np.testing.assert_allclose(m @ f.ravel(), 0.3 + 2.0 * x - 1.5 * y + 0.7 * x * y, atol=1e-13)
    np.testing.assert_allclose(np.asarray(m.sum(axis=1)).ravel(), 1.0, atol=1e-14)
    # Grid nodes and the far edges are read exactly.
    m = g.bilinear(np.array([-1.0, 1.0, 0.2]), np.array([-0.5, 0.6, 0.1]))
    np.testing.assert_allclose(m @ f.ravel(), [f[0, 0], f[-1, -1], f[6, 12]], atol=1e-13)


def test_bilinear_refuses_points_outside():
    g = Grid2D(0.0, 0.0, 1.0, (3, 3))
    with pytest.raises(ValueError, match="outside"):
        g.bilinear(np.array([2.5]), np.array([1.0]))


def test_bounding_grid_covers_the_points_on_the_pixel_lattice():
    rng = np.random.default_rng(1)
    x = rng.uniform(-3.3, 2.1, 100)
    y = rng.uniform(0.7, 5.2, 100)
    g = bounding_grid(x, y, 0.25, margin=1)
    assert g.contains(x, y)
    assert g.x0 / 0.25 == pytest.approx(round(g.x0 / 0.25))
    assert g.x0 <= x.min() - 0.25 + 1e-12 and g.x()[-1] >= x.max() + 0.25 - 1e-12
    assert g.y0 <= y.min() - 0.25 + 1e-12 and g.y()[-1] >= y.max() + 0.25 - 1e-12
    assert g.shape[1] <= (x.max() - x.min()) / 0.25 + 4
