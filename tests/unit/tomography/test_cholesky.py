"""In-place BLAS on sub-blocks, LAPACK and blocked Cholesky, triangular solves."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from morfeo_calib.tomography import _blas
from morfeo_calib.tomography.cholesky import cholesky, one_norm_symmetric

DTYPES = [(np.float64, 1e-12), (np.float32, 2e-4)]


def _spd(n, dtype=np.float64, seed=0):
    a = np.random.default_rng(seed).standard_normal((n, n))
    return (a @ a.T / n + np.eye(n)).astype(dtype)


@pytest.mark.parametrize("dtype,tol", DTYPES)
def test_blas_calls_update_sub_blocks_in_place(dtype, tol):
    rng = np.random.default_rng(1)
    big = np.asfortranarray(rng.standard_normal((40, 40)).astype(dtype))
    a = np.asfortranarray(rng.standard_normal((12, 7)).astype(dtype))
    b = np.asfortranarray(rng.standard_normal((9, 7)).astype(dtype))
    sub = big[3:15, 5:14]
    expect = 2.0 * a @ b.T + 0.5 * sub
    _blas.gemm("N", "T", 2.0, a, b, 0.5, sub)
    np.testing.assert_allclose(big[3:15, 5:14], expect, rtol=tol, atol=tol)
    c = big[20:32, 20:32]
    before = np.array(c)
    _blas.syrk("L", "N", -1.0, a, 1.0, c)
    np.testing.assert_allclose(np.tril(c), np.tril(before - a @ a.T), rtol=tol, atol=tol * 10)
    np.testing.assert_array_equal(np.triu(c, 1), np.triu(before, 1))  # other triangle kept
    spd = np.asfortranarray(_spd(12, dtype))
    chol = spd.copy(order="F")
    assert _blas.potrf("L", chol) == 0
    low = np.tril(chol)
    np.testing.assert_allclose(low @ low.T, spd, rtol=tol, atol=tol * 10)
    rhs = big[:12, 30:35]
    orig = np.array(rhs)
    _blas.trsm("L", "L", "N", "N", 1.0, chol, rhs)
    np.testing.assert_allclose(low @ big[:12, 30:35], orig, rtol=tol * 10, atol=tol * 10)


def test_blas_refuses_bad_layouts():
    c_order = np.zeros((5, 5))
    with pytest.raises(ValueError):
        _blas.leading_dimension(c_order[:, :3])
    with pytest.raises(TypeError):
        _blas.gemm("N", "N", 1.0, np.zeros((2, 2), np.float32, order="F"),
                   np.zeros((2, 2), order="F"), 0.0, np.zeros((2, 2), order="F"))  # fmt: skip
    with pytest.raises(ValueError):
        _blas.gemm("N", "N", 1.0, np.zeros((2, 3), order="F"), np.zeros((2, 2), order="F"),
                   0.0, np.zeros((2, 2), order="F"))  # fmt: skip
    with pytest.raises(TypeError):
        _blas.potrf("L", np.eye(3, dtype=np.int64))


@pytest.mark.parametrize("dtype,tol", DTYPES)
@pytest.mark.parametrize(
    "method,block,update",
    [("lapack", 0, "syrk"), ("blocked", 1, "syrk"), ("blocked", 7, "syrk"),
     ("blocked", 16, "gemm"), ("blocked", 500, "syrk")],
)  # fmt: skip
def test_factorizations_agree_with_numpy(dtype, tol, method, block, update):
    n = 53
    a = _spd(n, dtype)
    f = cholesky(a, method=method, block=max(block, 1), update=update)
    ref = np.linalg.cholesky(a.astype(np.float64))
    np.testing.assert_allclose(np.tril(f.lfactor), ref, rtol=tol * 10, atol=tol * 10)
    np.testing.assert_allclose(f.diagonal(), np.diag(ref), rtol=tol * 10)
    assert f.dtype == dtype


def test_in_place_layouts_and_scipy_convention():
    a = _spd(30)
    for order, lower in (("F", True), ("C", False)):
        buf = np.array(a, order=order)
        f = cholesky(buf, overwrite_a=True)
        assert f.c is buf and f.lower is lower
        b = np.random.default_rng(3).standard_normal((30, 4))
        np.testing.assert_allclose(sla.cho_solve((f.c, f.lower), b), np.linalg.solve(a, b))
    untouched = np.array(a)
    cholesky(untouched)
    np.testing.assert_array_equal(untouched, a)


@pytest.mark.parametrize("order", ["F", "C"])
def test_solves_in_place(order):
    a = _spd(40, seed=4)
    f = cholesky(a)
    rng = np.random.default_rng(5)
    b = np.array(rng.standard_normal((40, 6)), order=order)
    expect = np.linalg.solve(a, b)
    x = f.solve(b, overwrite_b=True)
    assert np.shares_memory(x, b)
    np.testing.assert_allclose(x, expect, rtol=1e-10, atol=1e-12)
    p = np.array(rng.standard_normal((5, 40)), order=order)
    expect = p @ np.linalg.inv(a)
    y = f.solve_right(p, overwrite_p=True)
    assert np.shares_memory(y, p)
    np.testing.assert_allclose(y, expect, rtol=1e-10, atol=1e-12)
    v = rng.standard_normal(40)
    np.testing.assert_allclose(f.solve(v), np.linalg.solve(a, v))


def test_condition_estimate_and_failure():
    a = _spd(60, seed=6)
    a[np.diag_indices(60)] += np.logspace(0, 4, 60)
    f = cholesky(a)
    est = 1.0 / f.rcond(one_norm_symmetric(a, chunk=7))
    true = np.linalg.cond(a, 1)
    assert true / 3 <= est <= true * 1.0001
    bad = _spd(10)
    bad[4, 4] = -1.0
    for method in ("lapack", "blocked"):
        with pytest.raises(np.linalg.LinAlgError):
            cholesky(bad, method=method, block=3)


def test_one_norm_from_the_lower_triangle_only():
    a = _spd(45, seed=9)
    a[0, 5] = 3.0  # keep it symmetric with a dominant off-diagonal pair
    a[5, 0] = 3.0
    full = np.abs(a).sum(axis=0).max()
    garbage = np.array(a, order="F")
    garbage[np.triu_indices(45, 1)] = np.nan
    for chunk in (1, 8, 100):
        assert one_norm_symmetric(a, chunk=chunk) == pytest.approx(full)
        assert one_norm_symmetric(garbage, lower=True, chunk=chunk) == pytest.approx(full)


@pytest.mark.parametrize("panel", [1, 3, 50])
def test_lower_update_by_panels(panel):
    from morfeo_calib.tomography.cholesky import lower_update_

    rng = np.random.default_rng(10)
    a = np.asfortranarray(rng.standard_normal((23, 9)))
    c = np.asfortranarray(rng.standard_normal((23, 23)))
    expect = np.tril(-2.0 * a @ a.T + 0.5 * c)
    upper = np.triu(c, 1)
    lower_update_(c, a, -2.0, 0.5, panel)
    np.testing.assert_allclose(np.tril(c), expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.triu(c, 1), upper)
