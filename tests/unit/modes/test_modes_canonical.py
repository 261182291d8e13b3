"""Canonical eigenbases: independent of the rotation LAPACK picks and of the thread count."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from morfeo_calib.modes.canonical import (
    align,
    canonical_eigenvectors,
    clusters,
    reference_vectors,
)
from morfeo_calib.modes.stage import compute
from morfeo_calib.pipeline.stage import StageContext


def _rotation(k, rng):
    q, _ = np.linalg.qr(rng.normal(size=(k, k)))
    return q


def test_reference_vectors_are_fixed_numbers():
    r = reference_vectors(5, [0, 3])
    assert r.shape == (5, 2)
    assert np.all((r >= -0.5) & (r < 0.5))
    np.testing.assert_array_equal(r, reference_vectors(5, [0, 3]))
    np.testing.assert_array_equal(r[:, 1], reference_vectors(5, [3])[:, 0])
    assert len(np.unique(r)) == r.size


def test_clusters_group_equal_values_only():
    v = np.array([5.0, 3.0, 3.0 * (1 + 1e-12), 2.0, 1.0, 1.0, 1.0, 0.5])
    assert clusters(v) == [slice(0, 1), slice(1, 3), slice(3, 4), slice(4, 7), slice(7, 8)]
    assert clusters(np.array([1.0, 1.0 + 1e-4])) == [slice(0, 1), slice(1, 2)]


def test_any_basis_of_a_degenerate_subspace_gives_the_same_canonical_basis():
    rng = np.random.default_rng(0)
    n = 30
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    lam = np.array([9.0, 4.0, 4.0, 4.0, 2.0, 1.0, 1.0])
    a = (q[:, :7] * lam) @ q[:, :7].T
    w, v = np.linalg.eigh(a)
    w, v = w[::-1][:7], v[:, ::-1][:, :7]
    base = canonical_eigenvectors(w, v)
    for _ in range(5):  # rotate each cluster, flip signs: same canonical basis
        u = v.copy()
        u[:, 1:4] = u[:, 1:4] @ _rotation(3, rng)
        u[:, 5:7] = u[:, 5:7] @ _rotation(2, rng)
        u *= rng.choice([-1.0, 1.0], size=7)
        np.testing.assert_allclose(canonical_eigenvectors(w, u), base, atol=1e-12)
    # still orthonormal eigenvectors of a
    np.testing.assert_allclose(base.T @ base, np.eye(7), atol=1e-12)
    np.testing.assert_allclose(a @ base, base * w, atol=1e-12)
    # the convention: Rᵀ V lower triangular with a positive diagonal in each cluster
    r = reference_vectors(n, range(7))
    b = r[:, 1:4].T @ base[:, 1:4]
    assert np.all(np.diag(b) > 0)
    np.testing.assert_allclose(np.triu(b, 1), 0.0, atol=1e-12)
    assert float(r[:, 0] @ base[:, 0]) > 0


def test_align_keeps_the_span():
    rng = np.random.default_rng(1)
    v, _ = np.linalg.qr(rng.normal(size=(12, 3)))
    out = align(v, reference_vectors(12, range(3)))
    np.testing.assert_allclose(out @ out.T, v @ v.T, atol=1e-13)


@pytest.fixture(scope="module")
def bases_by_threads(mini_cfg):
    out = {}
    for n in (1, 2):
        with threadpool_limits(limits=n):
            ctx = StageContext(mini_cfg, {}, {}, lambda fn, items: [fn(x) for x in items])
            out[n] = compute(ctx)
    return out


def test_modal_bases_product_does_not_depend_on_the_blas_thread_count(bases_by_threads):
    one, two = bases_by_threads[1], bases_by_threads[2]
    assert set(one.datasets) == set(two.datasets)
    for name, ds in one.datasets.items():
        a, b = np.asarray(ds.data), np.asarray(two.datasets[name].data)
        rel = np.linalg.norm(a - b) / np.linalg.norm(a)
        assert rel <= 1e-10, (name, rel)
    assert one.metadata == two.metadata
