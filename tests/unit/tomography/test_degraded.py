"""Degraded reconstructors by Woodbury update equal the direct MMSE solve (the oracle)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.degraded import (
    pattern_update,
    slope_index,
    slope_space_matrix,
    update_condition_bound,
)
from morfeo_calib.tomography.mmse import mmse_reconstructor, normal_matrix
from morfeo_calib.tomography.ttf import TTFFilter

N_SUB = (14, 12, 16, 13)  # subapertures of four WFS
N_MODES = 70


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
    return ttf.apply(d), noise, 1.0 / prior_var


def _direct(d_f, noise, cphi_inv, present):
    keep = [p for p, ok in zip(noise.parts, present, strict=True) if ok]
    kept, _ = slope_index([2 * n for n in N_SUB], present)
    r, diag = mmse_reconstructor(d_f[kept], StackedNoise(keep), cphi_inv)
    return r, diag


@pytest.mark.parametrize("n_missing", [1, 2, 3])
def test_update_equals_direct_solve_for_every_pattern(n_missing):
    d_f, noise, cphi_inv = _problem()
    r, _ = mmse_reconstructor(d_f, noise, cphi_inv)
    b = slope_space_matrix(d_f, r)
    sizes = [2 * n for n in N_SUB]
    for missing in itertools.combinations(range(len(N_SUB)), n_missing):
        present = [i not in missing for i in range(len(N_SUB))]
        kept, miss = slope_index(sizes, present)
        up = pattern_update(b, kept, miss)
        r_k = up.apply(r)
        direct, _ = _direct(d_f, noise, cphi_inv, present)
        err = np.linalg.norm(r_k - direct) / np.linalg.norm(direct)
        assert err <= 1e-10, (missing, err)


def test_left_factor_commutes_with_the_update():
    """(L R)_K from the nominal L R equals L R_K: the command matrix needs no R_K."""
    d_f, noise, cphi_inv = _problem(1)
    r, _ = mmse_reconstructor(d_f, noise, cphi_inv)
    b = slope_space_matrix(d_f, r)
    left = np.random.default_rng(3).standard_normal((9, N_MODES))
    kept, miss = slope_index([2 * n for n in N_SUB], [True, False, True, False])
    up = pattern_update(b, kept, miss)
    np.testing.assert_allclose(up.apply(left @ r), left @ up.apply(r), rtol=1e-12, atol=1e-14)


def test_condition_bound_holds_and_lambda_is_the_smallest_eigenvalue():
    d_f, noise, cphi_inv = _problem(2)
    r, diag = mmse_reconstructor(d_f, noise, cphi_inv)
    b = slope_space_matrix(d_f, r)
    present = [False, True, True, True]
    kept, miss = slope_index([2 * n for n in N_SUB], present)
    up = pattern_update(b, kept, miss)
    s = np.eye(miss.size) - b[np.ix_(miss, miss)]
    ev = np.linalg.eigvals(s)
    assert np.abs(ev.imag).max() < 1e-10 and ev.real.min() > 0 and ev.real.max() <= 1 + 1e-12
    assert up.lambda_min == pytest.approx(ev.real.min(), rel=1e-6)
    # κ(N_K) (2-norm, exact) never exceeds the bound built on the nominal κ(N)
    keep = [p for p, ok in zip(noise.parts, present, strict=True) if ok]
    nk = normal_matrix(d_f[kept], StackedNoise(keep), cphi_inv)
    n0 = normal_matrix(d_f, noise, cphi_inv)
    assert np.linalg.cond(nk) <= update_condition_bound(np.linalg.cond(n0), up) * (1 + 1e-9)


def test_float32_slope_space_matrix_stays_close():
    """B stored in float32 still gives the degraded R to float32 accuracy."""
    d_f, noise, cphi_inv = _problem(4)
    r64, _ = mmse_reconstructor(d_f, noise, cphi_inv)
    r32 = r64.astype(np.float32)
    b32 = slope_space_matrix(d_f, r32)
    assert b32.dtype == np.float32
    present = [True, True, False, True]
    kept, miss = slope_index([2 * n for n in N_SUB], present)
    r_k = pattern_update(b32, kept, miss).apply(r32)
    direct, _ = _direct(d_f, noise, cphi_inv, present)
    assert np.linalg.norm(r_k - direct) / np.linalg.norm(direct) < 1e-5


def test_no_missing_wfs_is_the_nominal_and_all_missing_is_refused():
    d_f, noise, cphi_inv = _problem()
    r, _ = mmse_reconstructor(d_f, noise, cphi_inv)
    b = slope_space_matrix(d_f, r)
    sizes = [2 * n for n in N_SUB]
    kept, miss = slope_index(sizes, [True] * 4)
    np.testing.assert_array_equal(pattern_update(b, kept, miss).apply(r), r)
    with pytest.raises(ValueError, match="every WFS is missing"):
        slope_index(sizes, [False] * 4)
    with pytest.raises(ValueError, match="4 WFS sizes for 3"):
        slope_index(sizes, [True] * 3)
