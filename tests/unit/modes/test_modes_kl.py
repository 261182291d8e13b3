"""KL basis: normalisation, orthogonality, piston, ordering, diagonal covariance, fixed modes."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.atmosphere.vonkarman import opd_factor, phase_covariance
from morfeo_calib.modes.influence import GaussianInfluence, influence_matrix
from morfeo_calib.modes.kl import kl_basis, sampled_covariance
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import dm_model, layer_model, modal_basis
from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.optics.grids import square_grid_positions

D, DIN, PITCH, R0, L0 = 6.0, 1.5, 0.6, 0.155, 25.0


@pytest.fixture(scope="module")
def setup():
    pos = square_grid_positions(0.5 * D, PITCH, 0.5 * DIN)
    g = GaussianInfluence(PITCH, 0.3)
    kl = kl_basis(pos, g, D, R0, L0, inner_diameter=DIN, n_zernike=3)
    pts, w, index, n = plane_grid_samples(D, DIN, kl.spacing)
    return pos, g, kl, pts, w / w.sum(), index, n


def test_unit_rms_zero_mean_orthonormal(setup):
    pos, g, kl, pts, w, _, _ = setup
    assert kl.m2c.shape == (len(pos), len(pos) - 1)
    s = np.asarray(influence_matrix(pos, g, pts) @ kl.m2c)
    np.testing.assert_allclose(w @ s, 0.0, atol=1e-10)  # piston removed
    np.testing.assert_allclose((s * w[:, None]).T @ s, np.eye(s.shape[1]), atol=1e-8)
    # on an independent, 4× finer sampling of the annulus: 1 m RMS and zero mean up to
    # the sampling of the definition (a third of the pitch)
    fpts, fw, _, _ = plane_grid_samples(D, DIN, PITCH / 12)
    fw = fw / fw.sum()
    fs = np.asarray(influence_matrix(pos, g, fpts) @ kl.m2c)
    rms = np.sqrt(fw @ fs**2)
    assert np.abs(rms[:30] - 1).max() < 6e-3
    assert np.abs(rms - 1).max() < 4e-2
    assert np.abs(fw @ fs).max() < 1.5e-2


def test_variances_ordered_and_covariance_diagonal(setup):
    pos, g, kl, pts, w, _, _ = setup
    v = kl.variances
    assert np.all(np.diff(v[kl.n_zernike :]) <= 1e-12 * v[0])
    assert v[-1] >= 0 and v[kl.n_zernike] > 10 * v[-50]
    # independent covariance of the mode coefficients: dense B between all samples
    s = np.asarray(influence_matrix(pos, g, pts) @ kl.m2c[:, :40])
    dist = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    b = phase_covariance(dist, R0, L0) * opd_factor(500e-9)
    sw = s * w[:, None]
    cov = sw.T @ b @ sw
    np.testing.assert_allclose(np.diag(cov)[kl.n_zernike :], v[kl.n_zernike : 40], rtol=1e-8)
    off = cov[kl.n_zernike :, kl.n_zernike :] - np.diag(np.diag(cov)[kl.n_zernike :])
    assert np.abs(off).max() < 1e-9 * v[0]


def test_fft_covariance_equals_dense_double_sum(setup):
    pos, g, kl, pts, w, index, n = setup
    f = influence_matrix(pos, g, pts)
    fw = (f.T.multiply(w)).T.tocsr()
    got = sampled_covariance(fw, index, n, kl.spacing, R0, L0, batch=7)
    dist = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    ref = fw.T @ (phase_covariance(dist, R0, L0) @ fw.toarray())
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


def test_fixed_zernike_modes_lead_and_are_excluded(setup):
    pos, g, kl, pts, w, _, _ = setup
    assert kl.n_zernike == 3
    f = influence_matrix(pos, g, pts)
    s = np.asarray(f @ kl.m2c)
    # modes 0-2 span the least-squares fits of Z2, Z3, Z4 (Gram-Schmidt in Noll order)
    z = zernike_basis([2, 3, 4], pts[:, 0], pts[:, 1], 0.5 * D)
    fit = np.linalg.lstsq(np.sqrt(w)[:, None] * f.toarray(), np.sqrt(w)[:, None] * z, rcond=None)[0]
    zs = np.asarray(f @ fit)
    zs -= w @ zs
    assert np.corrcoef(s[:, 0], zs[:, 0])[0, 1] > 1 - 1e-9  # tip, same sign
    # KL modes are orthogonal to the fitted tip, tilt, focus
    np.testing.assert_allclose((s[:, 3:] * w[:, None]).T @ zs, 0.0, atol=1e-8)


def test_n_modes_and_errors(setup):
    pos, g, _, _, _, _, _ = setup
    kl = kl_basis(pos, g, D, R0, L0, inner_diameter=DIN, n_modes=12)
    assert kl.m2c.shape == (len(pos), 12) and kl.n_zernike == 0
    with pytest.raises(ValueError, match="without piston"):
        kl_basis(pos, g, D, R0, L0, n_modes=len(pos))


def test_config_modal_bases(mini_cfg):
    m4 = dm_model(mini_cfg, "M4")
    b = modal_basis(mini_cfg, m4)
    assert b.m2c.shape == (m4.n_actuators, 70) and b.first_mode == 2
    # DM2 starts at mode 5: its modes are orthogonal to piston, tip, tilt and focus fits
    dm2 = dm_model(mini_cfg, "DM2")
    b2 = modal_basis(mini_cfg, dm2)
    assert b2.m2c.shape == (dm2.n_actuators, 40) and b2.first_mode == 5
    pts, w, _, _ = plane_grid_samples(dm2.metapupil_m, dm2.inner_diameter_m, 1.6 / 3)
    w = w / w.sum()
    f = influence_matrix(dm2.positions, dm2.influence, pts)
    s = np.asarray(f @ b2.m2c)
    zfit = np.linalg.lstsq(
        np.sqrt(w)[:, None] * f.toarray(),
        np.sqrt(w)[:, None]
        * zernike_basis([1, 2, 3, 4], pts[:, 0], pts[:, 1], 0.5 * dm2.metapupil_m),
        rcond=None,
    )[0]
    np.testing.assert_allclose((s * w[:, None]).T @ np.asarray(f @ zfit), 0.0, atol=1e-6)
    lay = modal_basis(mini_cfg, layer_model(mini_cfg, 1))
    assert lay.m2c.shape[1] == 50 and lay.first_mode == 7
    # the other bases (Zernike fits are normalised on the quarter-pitch sampling)
    zer = modal_basis(mini_cfg, _with_basis(dm2, "zernike"))
    pts, w, _, _ = plane_grid_samples(dm2.metapupil_m, dm2.inner_diameter_m, 0.4)
    w = w / w.sum()
    sz = np.asarray(influence_matrix(dm2.positions, dm2.influence, pts) @ zer.m2c)
    np.testing.assert_allclose(np.sqrt(w @ sz**2), 1.0, rtol=1e-10)
    np.testing.assert_allclose(w @ sz, 0.0, atol=1e-8)
    zon = modal_basis(mini_cfg, _with_basis(dm2, "zonal"))
    np.testing.assert_array_equal(zon.m2c, np.eye(dm2.n_actuators))


def _with_basis(pm, basis):
    from dataclasses import replace

    return replace(pm, basis=basis)


def test_complement_deflation_is_the_explicit_complement():
    # the eigen-decomposition of c on the complement of q, done in the full space, agrees
    # with the one on an explicit orthonormal basis of the complement, at the scale of c
    # (OPD covariances are ~1e-13 m²: the shift must not set the solver's accuracy)
    from morfeo_calib.modes.kl import complement_deflated

    rng = np.random.default_rng(3)
    n, k = 40, 4
    a = rng.standard_normal((n, n))
    c = 1e-13 * (a @ a.T) / n
    full, _ = np.linalg.qr(rng.standard_normal((n, k)), mode="complete")
    q, perp = full[:, :k], full[:, k:]
    explicit = np.sort(np.linalg.eigvalsh(perp.T @ c @ perp))[::-1]
    lam, vec = np.linalg.eigh(complement_deflated(c, q))
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    assert np.allclose(lam[: n - k], explicit, rtol=1e-9, atol=1e-12 * explicit[0])
    assert np.allclose(lam[n - k :], -np.trace(c))  # the fixed directions, below all
    assert np.abs(q.T @ vec[:, : n - k]).max() < 1e-10  # eigenvectors in the complement


def test_cluster_end_completes_a_degenerate_cluster():
    from morfeo_calib.modes.kl import cluster_end

    v = np.array([5.0, 4.0, 3.0, 3.0, 3.0, 2.0, 1.0])
    assert cluster_end(v, 2) == 2 and cluster_end(v, 6) == 6
    assert cluster_end(v, 3) == cluster_end(v, 4) == cluster_end(v, 5) == 5
    assert cluster_end(v, 0) == 0


def test_mode_count_cutting_a_degenerate_pair_keeps_a_canonical_prefix(setup):
    # a square grid's KL pairs of odd azimuthal order are degenerate: a mode count that
    # ends inside a pair must return the canonical pair's first vector, i.e. the same
    # columns as a count that keeps the whole pair (not whatever rotation LAPACK gives)
    pos, g, kl, _, _, _, _ = setup
    v = kl.variances[kl.n_zernike :]
    rel = np.abs(np.diff(v)) / v[1:]
    cut = 3 + int(np.argmax(rel[3:] < 1e-9))  # mode `cut` (0-based) pairs with `cut + 1`
    assert rel[cut] < 1e-9
    n = kl.n_zernike + cut + 1  # ends between the two modes of the pair
    short = kl_basis(pos, g, D, R0, L0, inner_diameter=DIN, n_zernike=3, n_modes=n)
    long = kl_basis(pos, g, D, R0, L0, inner_diameter=DIN, n_zernike=3, n_modes=n + 1)
    assert short.m2c.shape[1] == n
    assert np.allclose(short.m2c, long.m2c[:, :n], rtol=0, atol=1e-9 * np.abs(long.m2c).max())
