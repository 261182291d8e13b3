"""Influence functions: Gaussian closed forms, HDF5 sampled maps, sparse sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from morfeo_calib.config.models import InfluenceFunction
from morfeo_calib.modes.influence import (
    GaussianInfluence,
    SampledInfluence,
    erf_difference,
    influence_matrix,
    load_influence_hdf5,
    make_influence,
    save_influence_hdf5,
)


def test_gaussian_coupling_at_one_pitch():
    g = GaussianInfluence(0.5, 0.3)
    assert g.values(np.array([0.5, 0.0])) == pytest.approx(0.3, rel=1e-14)
    assert g.values(np.array([0.0, -0.5])) == pytest.approx(0.3, rel=1e-14)
    assert g.values(np.array([0.0, 0.0])) == 1.0
    assert g.values(np.array([g.support_radius(1e-10), 0.0])) == pytest.approx(1e-10)
    assert g.sigma == pytest.approx(0.5 / math.sqrt(2 * math.log(1 / 0.3)))


def test_erf_difference_is_accurate_in_the_tails():
    for a, b in [(5.0, 5.2), (-6.1, -6.0), (-0.3, 0.4), (9.0, 9.001)]:
        ref, _ = quad(
            lambda t: 2 / math.sqrt(math.pi) * math.exp(-t * t), a, b, epsabs=0, epsrel=1e-13
        )
        got = erf_difference(np.array([a]), np.array([b]))[0]
        assert got == pytest.approx(ref, rel=1e-11)


def test_gaussian_segment_integrals_match_quadrature():
    g = GaussianInfluence(0.8, 0.25)
    rng = np.random.default_rng(3)
    w = rng.uniform(-3, 3, (200, 2))
    e = rng.uniform(-2, 2, (200, 2))
    got = g.segment_integrals(w, e)
    xg, wg = np.polynomial.legendre.leggauss(120)
    t = 0.5 * (xg + 1)
    pts = w[:, None, :] + t[None, :, None] * e[:, None, :]
    ref = g.values(pts) @ (0.5 * wg)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-300)


def _gaussian_maps(g, n, pixel):
    c = (np.arange(n) - 0.5 * (n - 1)) * pixel
    xx, yy = np.meshgrid(c, c)
    return g.values(np.stack([xx, yy], axis=-1))


def test_hdf5_roundtrip_shared_map(tmp_path):
    g = GaussianInfluence(0.5, 0.3)
    pixel = 0.05
    maps = _gaussian_maps(g, 61, pixel)
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [0.1, -0.7]])
    path = tmp_path / "ifs.h5"
    save_influence_hdf5(path, pos, maps, pixel)
    got_pos, inf = load_influence_hdf5(path)
    np.testing.assert_array_equal(got_pos, pos)
    assert inf.shared and inf.pixel_m == pixel
    # the spline interpolates the samples exactly …
    c = (np.arange(61) - 30) * pixel
    on = np.column_stack([c[::7], c[3::7][: len(c[::7])]])
    np.testing.assert_allclose(inf.values(on), g.values(on), atol=1e-12)
    # … and the Gaussian between them; 0 outside the map
    rng = np.random.default_rng(0)
    d = rng.uniform(-1.2, 1.2, (500, 2))
    np.testing.assert_allclose(inf.values(d), g.values(d), atol=2e-5)
    assert inf.values(np.array([[2.5, 0.0]]))[0] == 0.0
    # segment integrals of the interpolant converge to the closed form
    w = rng.uniform(-1, 1, (50, 2))
    e = rng.uniform(-0.5, 0.5, (50, 2))
    np.testing.assert_allclose(inf.segment_integrals(w, e), g.segment_integrals(w, e), atol=2e-5)
    # make_influence reads the file for kind "file"
    fp, inf2 = make_influence(InfluenceFunction(kind="file", path=str(path)), 0.5)
    np.testing.assert_array_equal(fp, pos)
    assert isinstance(inf2, SampledInfluence)


def test_hdf5_per_actuator_maps(tmp_path):
    g = GaussianInfluence(0.5, 0.3)
    base = _gaussian_maps(g, 41, 0.05)
    maps = np.stack([base, 2 * base, 0.5 * base])
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    path = tmp_path / "per_act.h5"
    save_influence_hdf5(path, pos, maps, 0.05)
    _, inf = load_influence_hdf5(path)
    d = np.array([[0.1, 0.05], [0.1, 0.05], [0.1, 0.05]])
    v = inf.values(d, np.array([0, 1, 2]))
    np.testing.assert_allclose(v / v[0], [1.0, 2.0, 0.5], rtol=1e-12)
    with pytest.raises(ValueError, match="actuator index"):
        inf.values(d)
    # influence_matrix uses each actuator's own map
    f = influence_matrix(pos, inf, pos + 0.1).toarray()
    np.testing.assert_allclose(np.diag(f), inf.values(np.full((3, 2), 0.1), [0, 1, 2]))


def test_hdf5_layout_errors(tmp_path):
    import h5py

    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        f["positions"] = np.zeros((3, 2))
    with pytest.raises(ValueError, match="influence"):
        load_influence_hdf5(bad)
    with pytest.raises(ValueError, match="one map per position"):
        save_influence_hdf5(tmp_path / "x.h5", np.zeros((3, 2)), np.zeros((2, 8, 8)), 0.1)


def test_influence_matrix_matches_dense_evaluation():
    g = GaussianInfluence(0.5, 0.3)
    rng = np.random.default_rng(5)
    pos = rng.uniform(-2, 2, (40, 2))
    pts = rng.uniform(-2.5, 2.5, (300, 2))
    pts[:3] = pos[:3]  # points exactly on actuators
    f = influence_matrix(pos, g, pts, tol=1e-10).toarray()
    dense = g.values(pts[:, None, :] - pos[None, :, :])
    np.testing.assert_allclose(f, np.where(dense > 1e-10, dense, 0.0), rtol=1e-14, atol=0)
    assert f[0, 0] == 1.0


def test_sampled_ifs_through_the_interaction_and_kl_paths(tmp_path):
    """A file holding sampled Gaussians behaves as the analytic Gaussian downstream."""
    from morfeo_calib.interaction.shack_hartmann import (
        subaperture_segments,
        zonal_interaction_matrix,
    )
    from morfeo_calib.modes.kl import kl_basis
    from morfeo_calib.optics.grids import square_grid_positions
    from morfeo_calib.optics.misregistration import lenslet_to_plane
    from morfeo_calib.optics.pupil import PupilGeometry
    from morfeo_calib.sensors.lenslets import LensletGrid, valid_subapertures

    g = GaussianInfluence(1.0, 0.3)
    pos = square_grid_positions(2.5, 1.0)
    path = tmp_path / "dm.h5"
    save_influence_hdf5(path, pos, _gaussian_maps(g, 161, 0.05), 0.05)  # 0 at ±4 pitches
    fpos, sampled = load_influence_hdf5(path)
    pupil = PupilGeometry(4.0, 0.2)
    grid = LensletGrid(4, 4.0, 0.05)
    seg = subaperture_segments(grid, pupil, valid_subapertures(grid, pupil))
    amap = lenslet_to_plane(grid, 0.0, 0.0, math.inf, 0.0)
    d_ref = zonal_interaction_matrix(seg, amap, pos, g).toarray()
    d_file = zonal_interaction_matrix(seg, amap, fpos, sampled).toarray()
    np.testing.assert_allclose(d_file, d_ref, rtol=0, atol=1e-4 * np.abs(d_ref).max())
    k_ref = kl_basis(pos, g, 5.0, 0.15, 25.0, n_modes=8)
    k_file = kl_basis(fpos, sampled, 5.0, 0.15, 25.0, n_modes=8, spacing=k_ref.spacing)
    np.testing.assert_allclose(k_file.variances, k_ref.variances, rtol=1e-3)
