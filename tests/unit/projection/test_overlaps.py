"""Zonal overlaps by pupil tiles against sparse influence matrices, and the factored
projection against the dense one (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.linalg import block_diag

from morfeo_calib.modes.influence import GaussianInfluence, influence_matrix
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.projection.fitting import (
    factored_cost,
    factored_projection_from_config,
    normal_from_overlaps,
    projection_from_config,
)
from morfeo_calib.projection.overlaps import ZonalPlane, tiles, zonal_overlaps
from morfeo_calib.projection.stage import _pupil_points, dm_names, layer_names


def _grid(pitch: float, half: float) -> np.ndarray:
    c = np.arange(-half, half + 1e-9, pitch)
    x, y = np.meshgrid(c, c)
    return np.column_stack([x.ravel(), y.ravel()])


def _pupil(n: int, diameter: float) -> np.ndarray:
    c = (np.arange(n) - 0.5 * (n - 1)) * diameter / n
    x, y = np.meshgrid(c, c)
    keep = np.hypot(x, y) <= diameter / 2
    return np.column_stack([x[keep], y[keep]])


def _sparse_maps(points, plane: ZonalPlane, theta) -> sp.csr_matrix:
    return influence_matrix(plane.positions, plane.influence, points + theta * plane.distance_m)


def test_tiles_partition_every_point_once():
    pts = _pupil(37, 8.0)
    cells = tiles(pts, 1.3)
    got = np.sort(np.concatenate(cells))
    np.testing.assert_array_equal(got, np.arange(len(pts)))
    for c in cells:  # each cell is compact: no wider than its side
        assert np.ptp(pts[c], axis=0).max() < 1.3 + 1e-9


@pytest.mark.parametrize("tile", [3, 8, 40])
def test_overlaps_equal_sparse_products(tile):
    """S_DD, S_DL, u, v equal Σ_d w_d Fᵀ W F from influence_matrix, whatever the tile."""
    pts = _pupil(30, 8.0)
    rng = np.random.default_rng(1)
    dms = [
        ZonalPlane(_grid(0.8, 4.4), GaussianInfluence(0.8, 0.3), 0.0),
        ZonalPlane(_grid(1.1, 6.6), GaussianInfluence(1.1, 0.2), 9000.0),
    ]
    layers = [
        ZonalPlane(_grid(0.7, 4.9), GaussianInfluence(0.7, 0.3), 2000.0),
        ZonalPlane(_grid(1.3, 7.8), GaussianInfluence(1.3, 0.3), 14000.0),
        ZonalPlane(_grid(0.9, 4.5), GaussianInfluence(0.9, 0.3), 0.0),
    ]
    dirs = np.array([[0.0, 0.0], [5e-5, -2e-5], [-7e-5, 6e-5]])
    w = np.array([0.5, 0.3, 0.2])
    wp = [rng.uniform(0.5, 1.5, len(pts)) for _ in dirs]
    ov = zonal_overlaps(pts, wp, dms, layers, dirs, w, tile_samples=tile)
    s_dd = s_dl = 0.0
    for k, th in enumerate(dirs):
        fd = sp.hstack([_sparse_maps(pts, p, th) for p in dms]).tocsr()
        fl = sp.hstack([_sparse_maps(pts, p, th) for p in layers]).tocsr()
        fdw = fd.multiply((w[k] * wp[k])[:, None]).T
        s_dd = s_dd + (fdw @ fd).toarray()
        s_dl = s_dl + (fdw @ fl).toarray()
        np.testing.assert_allclose(ov.u[:, k], fd.T @ wp[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ov.v[:, k], fl.T @ wp[k], rtol=1e-12, atol=1e-12)
        assert ov.pixel_weight_sums[k] == pytest.approx(wp[k].sum(), rel=1e-14)
    scale = np.abs(s_dl).max()
    np.testing.assert_allclose(ov.s_dd, s_dd, rtol=0, atol=1e-12 * np.abs(s_dd).max())
    np.testing.assert_allclose(ov.s_dl, s_dl, rtol=0, atol=1e-12 * scale)
    assert np.count_nonzero(ov.s_dl) > 0


def test_factored_projection_equals_dense_on_mini(mini_cfg):
    """The stage's route (tiles + modal sandwich) gives the dense route's M and P."""
    cfg = mini_cfg
    planes = plane_models(cfg)
    pts, wpix = _pupil_points(cfg)
    rng = np.random.default_rng(0)
    dms, layers = dm_names(cfg), layer_names(cfg)
    # any mode-to-command matrices: the identity holds for every Z
    z = {
        n: rng.standard_normal((planes[n].n_actuators, min(12, planes[n].n_actuators)))
        for n in planes
    }
    zonal = {
        n: ZonalPlane(planes[n].positions, planes[n].influence, planes[n].distance_m)
        for n in planes
    }

    def maps(tx, ty):
        th = np.array([tx, ty])
        a = sp.hstack([_sparse_maps(pts, zonal[n], th) for n in layers]) @ block_diag(
            *[z[n] for n in layers]
        )
        b = sp.hstack([_sparse_maps(pts, zonal[n], th) for n in dms]) @ block_diag(
            *[z[n] for n in dms]
        )
        return a, b

    dense = projection_from_config(cfg, maps, pixel_weights=wpix)
    fact = factored_projection_from_config(
        cfg,
        pts,
        [zonal[n] for n in dms],
        [zonal[n] for n in layers],
        [z[n] for n in dms],
        [z[n] for n in layers],
        pixel_weights=wpix,
    )
    np.testing.assert_allclose(
        fact.normal, dense.normal, rtol=0, atol=1e-12 * np.abs(dense.normal).max()
    )
    assert np.linalg.norm(fact.p - dense.p) <= 1e-10 * np.linalg.norm(dense.p)
    assert fact.lambda_max == pytest.approx(dense.lambda_max, rel=1e-12)


def test_normal_from_overlaps_piston_term():
    """With piston removal the fitted normal matrix is blind to a constant phase."""
    pts = _pupil(24, 8.0)
    dm = ZonalPlane(_grid(1.0, 5.0), GaussianInfluence(1.0, 0.3), 0.0)
    layer = ZonalPlane(_grid(1.0, 5.0), GaussianInfluence(1.0, 0.3), 0.0)
    ov = zonal_overlaps(pts, None, [dm], [layer], np.zeros((1, 2)), np.ones(1))
    n = len(dm.positions)
    # the command that makes the DM flat-ish over the pupil: least squares on a constant
    f = _sparse_maps(pts, dm, np.zeros(2)).toarray()
    flat = np.linalg.lstsq(f, np.ones(len(pts)), rcond=None)[0]
    m, _ = normal_from_overlaps(ov, [np.eye(n)], [np.eye(n)], np.ones(1), remove_piston=True)
    m_all, _ = normal_from_overlaps(ov, [np.eye(n)], [np.eye(n)], np.ones(1), remove_piston=False)
    assert flat @ m @ flat < 1e-6 * (flat @ m_all @ flat)


def test_factored_cost_grows_with_pixels_not_with_dense_maps():
    """MORFEO's planes (actuators, modes): the dense route's 1.2e15 flops and 44 GB per
    direction against a few 1e13 flops and a few GB."""
    acts = [5712, 5204, 4772, 4212, 3892, 3576, 3240, 2877, 2561, 2209]
    modes = [5000, 4600, 4200, 3800, 3500, 3200, 2900, 2600, 2300, 2000]
    dms = [(4600, 4519), (1164, 720), (1085, 1026)]
    mem, flops = factored_cost(160_080, list(zip(acts, modes, strict=True)), dms, 17)
    dense_flops = 2 * 160_080 * 17 * 6265 * (6265 + sum(modes))
    assert flops < dense_flops / 50
    assert mem < 8 * 2**30 < 160_080 * sum(modes) * 8


def test_add_block_is_the_outer_indexed_sum():
    from morfeo_calib.projection.overlaps import add_block

    rng = np.random.default_rng(5)
    s = rng.standard_normal((7, 11))
    rows, cols = np.array([0, 3, 4, 6]), np.array([1, 2, 5, 9, 10])
    x = rng.standard_normal((4, 5))
    expected = s.copy()
    expected[np.ix_(rows, cols)] += x
    add_block(s, rows, cols, x)
    assert np.array_equal(s, expected)
    with pytest.raises(ValueError, match="C-contiguous"):
        add_block(np.asfortranarray(s), rows, cols, x)


def test_add_block_into_an_empty_overlap():
    from morfeo_calib.projection.overlaps import add_block

    s = np.zeros((3, 0))  # e.g. S_DL with no layer
    add_block(s, np.array([0, 2]), np.zeros(0, dtype=np.int64), np.zeros((2, 0)))
    assert s.shape == (3, 0)
