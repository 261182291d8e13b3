"""Degraded command matrices by Woodbury update equal the direct MMSE solve (the oracle)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.degraded import (
    block,
    degraded_command,
    degraded_command_flops,
    slope_index,
    slope_space_blocks,
    slope_space_flops,
    unwhiten_cols,
    update_condition_bound,
    whiten_cols,
    whiten_rows,
)
from morfeo_calib.tomography.mmse import mmse_reconstructor, normal_matrix
from morfeo_calib.tomography.ttf import TTFFilter

N_SUB = (14, 12, 16, 13)  # subapertures of four WFS
N_MODES = 70
N_DM = 9


def _problem(seed: int = 0):
    """A small split-tomography problem with correlated, elongation-like x/y noise."""
    rng = np.random.default_rng(seed)
    centres = [rng.uniform(-4, 4, (n, 2)) for n in N_SUB]
    ttf = TTFFilter.from_centres(centres)
    m = ttf.n_slopes
    d = rng.standard_normal((m, N_MODES)) / np.sqrt(N_MODES)
    parts = []
    for n in N_SUB:
        xx = rng.uniform(0.5, 2.0, n)
        yy = rng.uniform(0.5, 2.0, n)
        xy = rng.uniform(-0.4, 0.4, n) * np.sqrt(xx * yy)
        parts.append(SlopeNoise(1e-2 * xx, 1e-2 * yy, 1e-2 * xy))
    noise = StackedNoise(parts)
    prior_var = 1.0 / np.arange(1, N_MODES + 1) ** (11 / 6)
    left = rng.standard_normal((N_DM, N_MODES))
    return ttf.apply(d), noise, 1.0 / prior_var, left


SIZES = [2 * n for n in N_SUB]


def _rows(d_f):
    off = np.cumsum([0, *SIZES])
    return lambda w: np.array(d_f[off[w] : off[w + 1]])


def _direct(d_f, noise, cphi_inv, present):
    keep = [p for p, ok in zip(noise.parts, present, strict=True) if ok]
    kept, _ = slope_index(SIZES, present)
    r, diag = mmse_reconstructor(d_f[kept], StackedNoise(keep), cphi_inv)
    return r, diag


def _nominal(seed=0, dtype=np.float64, panel=5):
    d_f, noise, cphi_inv, left = _problem(seed)
    r, diag = mmse_reconstructor(d_f, noise, cphi_inv)
    r = r.astype(dtype)
    blocks, flops = slope_space_blocks(_rows(d_f), r, noise.parts, panel=panel)
    return d_f, noise, cphi_inv, left, r, blocks, flops, diag


def test_whitening_helpers_are_w_and_its_inverse():
    _, noise, _, _ = _problem()
    p = noise.parts[0]
    a = np.random.default_rng(1).standard_normal((5, p.n_slopes))
    w = np.zeros((p.n_slopes, p.n_slopes))
    for i in range(p.n_slopes):  # W column by column from W e_i
        e = np.zeros((p.n_slopes, 1))
        e[i] = 1.0
        w[:, i] = whiten_rows(p, e)[:, 0]
    np.testing.assert_allclose(w.T @ w, np.linalg.inv(p.to_sparse().toarray()), rtol=1e-12)
    np.testing.assert_allclose(whiten_cols(p, a.copy()), a @ w, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(unwhiten_cols(p, a.copy()), a @ np.linalg.inv(w), rtol=1e-12)


def test_blocks_are_the_whitened_symmetric_slope_space_matrix():
    d_f, noise, cphi_inv, _, r, blocks, flops, _ = _nominal()
    c = noise.to_sparse().toarray()
    w = np.linalg.inv(np.linalg.cholesky(c))  # Wᵀ W = Cn⁻¹, lower triangular
    b_hat = w @ d_f @ r @ np.linalg.inv(w)
    off = np.cumsum([0, *SIZES])
    for i, j in itertools.product(range(len(SIZES)), repeat=2):
        want = b_hat[off[i] : off[i + 1], off[j] : off[j + 1]]
        np.testing.assert_allclose(block(blocks, i, j), want, rtol=1e-9, atol=1e-12)
    assert set(blocks) == {(i, j) for i in range(4) for j in range(i + 1)}
    np.testing.assert_allclose(b_hat, b_hat.T, atol=1e-12)
    ev = np.linalg.eigvalsh(0.5 * (b_hat + b_hat.T))
    assert ev.min() > -1e-12 and ev.max() < 1.0
    assert flops == slope_space_flops(SIZES, N_MODES, panel=5)


def test_slope_space_flops_follow_the_panel_formula():
    """``n m (m + p)`` when the panel width divides every WFS size; the lower half
    (plus the panels' diagonal blocks) of the general product's ``2 m² n``."""
    sizes, n, p = [96] * 6, 50, 16
    m = sum(sizes)
    assert slope_space_flops(sizes, n, p) == n * m * (m + p)
    # one panel per WFS: the 21 lower WFS-pair blocks in full
    assert slope_space_flops(sizes, n, 96) == 2 * n * 96 * 96 * 21


@pytest.mark.parametrize("n_missing", [1, 2, 3])
def test_update_equals_direct_solve_for_every_pattern(n_missing):
    d_f, noise, cphi_inv, left, r, blocks, _, _ = _nominal()
    q = left @ r
    for missing in itertools.combinations(range(len(N_SUB)), n_missing):
        present = [i not in missing for i in range(len(N_SUB))]
        got = degraded_command(q, blocks, noise.parts, present)
        direct, _ = _direct(d_f, noise, cphi_inv, present)
        want = left @ direct
        err = np.linalg.norm(got.q - want) / np.linalg.norm(want)
        assert err <= 1e-10, (missing, err)
        assert got.flops == degraded_command_flops(SIZES, N_DM, present)


def test_update_flops_count_the_cheapest_order():
    sizes, r = [100] * 6, 30
    present = [False, False, True, True, True, True]
    nm, k = 200.0, 400.0
    want = nm**3 / 3 + 2 * 21 * 8 * nm**2 + 2 * r * nm**2 + 2 * r * nm * k
    assert degraded_command_flops(sizes, r, present) == want
    assert degraded_command_flops(sizes, r, [True] * 6) == 0.0


def test_condition_bound_holds_and_lambda_is_the_smallest_eigenvalue():
    d_f, noise, cphi_inv, left, r, blocks, _, _ = _nominal(2)
    present = [False, True, True, True]
    got = degraded_command(left @ r, blocks, noise.parts, present)
    s = np.eye(SIZES[0]) - block(blocks, 0, 0)
    ev = np.linalg.eigvalsh(s)
    assert ev.min() > 0 and ev.max() <= 1 + 1e-12
    assert got.lambda_min == pytest.approx(ev.min(), rel=1e-6)
    # κ(N_K) (2-norm, exact) never exceeds the bound built on the nominal κ(N)
    kept, _ = slope_index(SIZES, present)
    keep = [p for p, ok in zip(noise.parts, present, strict=True) if ok]
    nk = normal_matrix(d_f[kept], StackedNoise(keep), cphi_inv)
    n0 = normal_matrix(d_f, noise, cphi_inv)
    bound = update_condition_bound(np.linalg.cond(n0), got.lambda_min)
    assert np.linalg.cond(nk) <= bound * (1 + 1e-9)


def test_float32_products_give_float32_accuracy():
    """R, B̂ and Q in float32 (the full-scale dtype): the update stays at float32
    rounding of the direct float64 solve (measured here ≈ 1.5e-7, as the direct
    solve's own float32 rounding)."""
    d_f, noise, cphi_inv, left, r32, blocks, _, _ = _nominal(4, dtype=np.float32)
    assert all(b.dtype == np.float32 for b in blocks.values())
    present = [True, True, False, False]
    got = degraded_command(left.astype(np.float32) @ r32, blocks, noise.parts, present)
    assert got.q.dtype == np.float32
    direct, _ = _direct(d_f, noise, cphi_inv, present)
    want = left @ direct
    assert np.linalg.norm(got.q - want) / np.linalg.norm(want) < 1e-6


def test_no_missing_wfs_is_the_nominal_and_bad_input_is_refused():
    _, noise, _, left, r, blocks, _, _ = _nominal()
    q = left @ r
    got = degraded_command(q, blocks, noise.parts, [True] * 4)
    np.testing.assert_array_equal(got.q, q)
    with pytest.raises(ValueError, match="every WFS is missing"):
        slope_index(SIZES, [False] * 4)
    with pytest.raises(ValueError, match="4 WFS sizes for 3"):
        slope_index(SIZES, [True] * 3)
    with pytest.raises(ValueError, match="Q has 5 slopes"):
        degraded_command(q[:, :5], blocks, noise.parts, [False, True, True, True])
    with pytest.raises(ValueError, match="panel must be"):
        slope_space_blocks(lambda w: None, r, noise.parts, panel=0)


def test_not_positive_definite_is_a_clear_error():
    _, noise, _, left, r, blocks, _, _ = _nominal()
    bad = dict(blocks)
    bad[(0, 0)] = 2.0 * np.eye(SIZES[0])  # λ(I − B̂_MM) = −1
    with pytest.raises(ValueError, match="not positive definite"):
        degraded_command(left @ r, bad, noise.parts, [False, True, True, True])


@pytest.mark.parametrize("lam, expect", [(0.3, np.float32), (1e-4, np.float64)])
def test_s_factor_dtype_follows_its_conditioning(lam, expect):
    """Ŝ = I − B̂_MM is factored in float32 when ε₃₂ κ(Ŝ) is small, else in float64; the
    reported λ_min is Ŝ's smallest eigenvalue either way."""
    from morfeo_calib.tomography.degraded import _factor_s

    rng = np.random.default_rng(3)
    n = 40
    q, _ = np.linalg.qr(rng.standard_normal((2 * n, 2 * n)))
    ev = np.linspace(lam, 0.9, 2 * n)  # eigenvalues of Ŝ
    b = (q * (1.0 - ev)) @ q.T  # B̂_MM over two missing WFS of n slopes
    blocks = {
        (0, 0): b[:n, :n].astype(np.float32),
        (1, 0): b[n:, :n].astype(np.float32),
        (1, 1): b[n:, n:].astype(np.float32),
    }
    factor, got = _factor_s(blocks, [0, 1], np.array([0, n, 2 * n]), np.float32)
    assert factor[0].dtype == expect
    assert got == pytest.approx(lam, rel=1e-2, abs=2e-6)
