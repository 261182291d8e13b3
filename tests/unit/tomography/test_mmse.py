"""MMSE reconstructor through Cholesky: closed forms, input forms, dtypes, diagnostics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.mmse import (
    invert_prior_blocks,
    mmse_reconstructor,
    normal_matrix,
    projected_reconstructor,
    wiener_reconstructor,
)


@pytest.fixture(scope="module")
def system():
    rng = np.random.default_rng(7)
    parts = []
    for k in (14, 11):
        xx, yy = 0.5 + rng.random(k), 0.5 + rng.random(k)
        parts.append(SlopeNoise(xx, yy, 0.4 * np.sqrt(xx * yy) * rng.uniform(-1, 1, k)))
    noise = StackedNoise(parts)
    m = noise.n_slopes
    sizes = (12, 9, 7)
    n = sum(sizes)
    d = rng.standard_normal((m, n))
    blocks = []
    for s in sizes:
        a = rng.standard_normal((s, s))
        blocks.append(a @ a.T / s + 0.3 * np.eye(s))
    cphi = np.zeros((n, n))
    o = 0
    for b in blocks:
        cphi[o : o + b.shape[0], o : o + b.shape[0]] = b
        o += b.shape[0]
    return d, noise, blocks, cphi


def test_equals_wiener_form_for_every_input_form(system):
    d, noise, blocks, cphi = system
    wiener = wiener_reconstructor(d, noise, cphi)
    inv_blocks = invert_prior_blocks(blocks)
    cn_forms = [noise, noise.inverse_sparse(), noise.inverse_sparse().toarray()]
    prior_forms = [inv_blocks, np.linalg.inv(cphi)]
    for cn_inv in cn_forms:
        for prior in prior_forms:
            r, diag = mmse_reconstructor(d, cn_inv, prior)
            np.testing.assert_allclose(r, wiener, rtol=1e-9, atol=1e-11 * np.abs(wiener).max())
            assert diag.residual < 1e-12
    # diagonal forms
    cn_diag = 1.0 / np.concatenate([np.concatenate([p.xx, p.yy]) for p in noise.parts])
    phi_diag = np.diag(cphi).copy()
    r, _ = mmse_reconstructor(d, cn_diag, 1.0 / phi_diag)
    w = wiener_reconstructor(d, np.diag(1.0 / cn_diag), np.diag(phi_diag))
    np.testing.assert_allclose(r, w, rtol=1e-9, atol=1e-12)


def test_normal_matrix(system):
    d, noise, blocks, cphi = system
    prior = np.linalg.inv(cphi)
    n = normal_matrix(d, noise, prior)
    expect = d.T @ noise.inverse_sparse() @ d + prior
    np.testing.assert_allclose(n, expect, rtol=1e-12, atol=1e-12)
    assert n.flags.f_contiguous


@pytest.mark.parametrize("method", ["lapack", "blocked"])
def test_float32_and_blocked(system, method):
    d, noise, blocks, cphi = system
    wiener = wiener_reconstructor(d, noise, cphi)
    r, diag = mmse_reconstructor(
        d.astype(np.float32), noise, invert_prior_blocks(blocks), method=method, block=5
    )
    assert r.dtype == np.float32
    assert np.abs(r - wiener).max() < 1e-4 * np.abs(wiener).max()
    assert diag.residual < 1e-5
    assert diag.dtype == "float32" and diag.method == method


def test_diagnostics(system):
    d, noise, blocks, cphi = system
    r, diag = mmse_reconstructor(d, noise, invert_prior_blocks(blocks))
    n = normal_matrix(d, noise, invert_prior_blocks(blocks))
    ref = np.linalg.cholesky(n)
    assert diag.chol_diag_min == pytest.approx(np.diag(ref).min())
    assert diag.chol_diag_max == pytest.approx(np.diag(ref).max())
    true = np.linalg.cond(n, 1)
    assert true / 3 <= diag.condition_estimate <= true * 1.0001
    assert set(diag.flops) == {"normal", "cholesky", "solve"}
    assert all(v >= 0 for v in diag.timings_s.values())


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_projected_route_equals_p_times_r(system, dtype, tol):
    d, noise, blocks, cphi = system
    rng = np.random.default_rng(8)
    p = rng.standard_normal((6, d.shape[1]))
    expect = p @ wiener_reconstructor(d, noise, cphi)
    prior = invert_prior_blocks(blocks)
    for cn_inv in (noise, noise.inverse_sparse()):
        dd = np.array(d, dtype=dtype)
        pp = np.array(p, dtype=dtype)
        m, diag = projected_reconstructor(
            dd, cn_inv, prior, pp, dtype=dtype, overwrite_d=True, overwrite_p=True
        )
        assert m.shape == (6, d.shape[0]) and m.dtype == dtype
        assert np.abs(m - expect).max() < tol * np.abs(expect).max()
        assert diag.residual < 10 * tol
        assert diag.flops["solve"] == pytest.approx(2.0 * d.shape[1] ** 2 * 6)
    # F-ordered D is handled too
    m2, _ = projected_reconstructor(np.asfortranarray(d), noise, prior, p)
    np.testing.assert_allclose(m2, expect, rtol=1e-9, atol=1e-12)


def test_input_validation(system):
    d, noise, blocks, cphi = system
    with pytest.raises(ValueError):
        mmse_reconstructor(d, noise, blocks[:2])
    with pytest.raises(ValueError):
        mmse_reconstructor(d, -np.ones(d.shape[0]), np.ones(d.shape[1]))
    with pytest.raises(TypeError):
        mmse_reconstructor(d, noise, np.ones(d.shape[1]), dtype=np.int32)
    with pytest.raises(ValueError):
        projected_reconstructor(d, noise, np.ones(d.shape[1]), np.ones((2, 3)))
    assert sp.issparse(noise.inverse_sparse())


@pytest.mark.parametrize("order", ["C", "F"])
def test_gram_by_panels(order):
    from morfeo_calib.tomography.mmse import _gram_

    g = np.array(np.random.default_rng(11).standard_normal((31, 17)), order=order)
    out = np.empty((17, 17), order="F")
    _gram_(g, out, panel=5)
    np.testing.assert_allclose(np.tril(out), np.tril(g.T @ g), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("order", ["F", "C"])
@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_in_place_route_equals_the_wiener_form(system, order, dtype, tol):
    """``overwrite_d``: R in the memory of D (C-ordered from a Fortran D), the residual
    on a row sketch; the same R as the Wiener form."""
    d, noise, blocks, cphi = system
    wiener = wiener_reconstructor(d, noise, cphi)
    work = np.array(d, dtype=dtype, order=order)
    r, diag = mmse_reconstructor(
        work, noise, invert_prior_blocks(blocks), dtype=dtype, overwrite_d=True
    )
    assert np.shares_memory(r, work) and r.dtype == dtype
    assert r.flags.c_contiguous == (order == "F")
    err = np.linalg.norm(r - wiener) / np.linalg.norm(wiener)
    assert err < tol
    assert diag.residual < (1e-12 if dtype == np.float64 else 1e-5)
