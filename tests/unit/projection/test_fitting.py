"""Projection P of layer modes onto DM modes over weighted directions (Fusco et al. 2001)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.config.models import Projection as ProjectionConfig
from morfeo_calib.projection.fitting import (
    accumulate_normal_equations,
    projection_from_config,
    projection_matrix,
)

D_PUPIL = 8.0


def _pupil(n=20):
    c = (np.arange(n) - (n - 1) / 2) * D_PUPIL / n
    x, y = np.meshgrid(c, c)
    keep = np.hypot(x, y) <= D_PUPIL / 2
    return x[keep], y[keep]


def _gaussians(x, y, centres, width):
    return np.column_stack(
        [np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * width**2)) for cx, cy in centres]
    )


def _toy_maps(altitude_layer, altitude_dm, layer_basis, dm_basis):
    """Maps for a direction: the pupil seen at altitude h is shifted by θ·h (NGS-like)."""
    x, y = _pupil()

    def maps(tx, ty):
        a = layer_basis(x + tx * altitude_layer, y + ty * altitude_layer)
        b = dm_basis(x + tx * altitude_dm, y + ty * altitude_dm)
        return a, b

    return maps


def _monomials_from(x, y, lo, hi, scale):
    u, v = x / scale, y / scale
    return np.column_stack(
        [u**a * v**b for t in range(lo, hi + 1) for a in range(t + 1) for b in [t - a]]
    )


@pytest.mark.parametrize("field", ["large_science_fov", "small_science_fov"])
def test_exactly_representable_layer_is_reproduced(mini_cfg, field):
    """A cubic layer at 10 km, DMs at 0 km (degrees 1-3) and 10 km (degrees 2-3).

    The altitude DM represents the layer's quadratic and cubic terms exactly in every
    direction; the layer's tilts (direction-independent up to piston) go to the ground DM.
    The altitude DM has no tilt, as for the real DM2, which would duplicate ground tilt.
    """
    cfg = mini_cfg.model_copy(
        update={"projection": ProjectionConfig(field=field, tikhonov_relative=1e-14)}
    )
    dirs, w = derived.projection_directions(cfg)
    assert len(w) == 17 and w.sum() == pytest.approx(1.0)
    x0, y0 = _pupil()
    h = 10000.0

    def maps(tx, ty):
        xl, yl = x0 + tx * h, y0 + ty * h
        a = _monomials_from(xl, yl, 1, 3, 6.0)
        b = np.hstack([_monomials_from(x0, y0, 1, 3, 4.0), _monomials_from(xl, yl, 2, 3, 5.0)])
        return a, b

    proj = projection_from_config(cfg, maps)
    assert proj.p.shape == (9 + 7, 9)
    rng = np.random.default_rng(0)
    xl = rng.standard_normal(9)
    for tx, ty in dirs:
        a, b = maps(tx, ty)
        res = a @ xl - b @ (proj.p @ xl)
        assert np.abs(res - res.mean()).max() < 1e-8 * np.abs(a @ xl).max()
    # with the configured regularisation (1e-3 relative) the shape is still close
    reg = projection_from_config(mini_cfg, maps)
    a, b = maps(*dirs[0])
    res = a @ xl - b @ (reg.p @ xl)
    assert np.abs(res - res.mean()).max() < 0.05 * np.abs(a @ xl).max()


def test_identity_when_dm_is_the_layer(mini_cfg):
    basis = lambda x, y: _gaussians(x, y, [(0, 0), (2, 1), (-1, -2), (3, -3)], 1.5)  # noqa: E731
    maps = _toy_maps(6000.0, 6000.0, basis, basis)
    cfg = mini_cfg.model_copy(update={"projection": ProjectionConfig(tikhonov_relative=0.0)})
    proj = projection_from_config(cfg, maps, remove_piston=False)
    np.testing.assert_allclose(proj.p, np.eye(4), atol=1e-10)


def test_matches_explicit_weighted_least_squares():
    rng = np.random.default_rng(1)
    a1, a2 = rng.standard_normal((30, 5)), rng.standard_normal((30, 5))
    b1, b2 = rng.standard_normal((30, 3)), rng.standard_normal((30, 3))
    wpix = rng.uniform(0.5, 1.0, 30)
    w = np.array([0.8, 0.2])
    proj = projection_matrix(
        [(a1, b1), (a2, b2)], w, pixel_weights=wpix, tikhonov_relative=0.01, remove_piston=False
    )
    m = w[0] * b1.T @ (wpix[:, None] * b1) + w[1] * b2.T @ (wpix[:, None] * b2)
    c = w[0] * b1.T @ (wpix[:, None] * a1) + w[1] * b2.T @ (wpix[:, None] * a2)
    lam = np.linalg.eigvalsh(m).max()
    assert proj.lambda_max == pytest.approx(lam)
    assert proj.tikhonov == pytest.approx(0.01 * lam)
    np.testing.assert_allclose(proj.p, np.linalg.solve(m + 0.01 * lam * np.eye(3), c))
    # stronger regularisation shrinks P
    stronger = projection_matrix([(a1, b1), (a2, b2)], w, tikhonov_relative=1.0)
    weak = projection_matrix([(a1, b1), (a2, b2)], w, tikhonov_relative=1e-6)
    assert np.linalg.norm(stronger.p) < np.linalg.norm(weak.p)


def test_piston_is_ignored_when_removed():
    x, y = _pupil()
    a = np.column_stack([np.ones_like(x), x])  # piston and tilt on the layer
    b = np.column_stack([x, y])
    proj = projection_matrix([(a, b)], [1.0], tikhonov_relative=0.0)
    np.testing.assert_allclose(proj.p[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(proj.p[:, 1], [1.0, 0.0], atol=1e-12)


def test_direction_count_must_match_weights():
    a, b = np.ones((4, 2)), np.ones((4, 1))
    with pytest.raises(ValueError):
        accumulate_normal_equations([(a, b)], [0.5, 0.5])
    with pytest.raises(ValueError):
        accumulate_normal_equations([(a, np.ones((3, 1)))], [1.0])


def test_no_direction_is_an_error_not_none():
    # zero directions and zero weights agree in count, but M and C do not exist
    with pytest.raises(ValueError, match="no directions"):
        accumulate_normal_equations([], [])
