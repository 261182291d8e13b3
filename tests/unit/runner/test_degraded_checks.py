"""The degraded command matrix's factor check against an independent truth: the MMSE
reconstructor of the kept WFS solved directly (``N_K⁻¹ D̃_Kᵀ C_K⁻¹``), on a small
random problem — not the Woodbury update the pipeline and the check both rest on."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from morfeo_calib.runner.degraded_checks import (
    degraded_factor_error,
    missing_weight,
    slope_space_block,
    whitening_matrix,
)
from morfeo_calib.sensors.noise import SlopeNoise

N_WFS, N_SUB, N_LAYER, N_DM = 3, 6, 14, 5


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(3)
    sizes = [2 * N_SUB] * N_WFS
    m = sum(sizes)
    parts = []
    for _ in range(N_WFS):
        xx, yy = rng.uniform(0.5, 2.0, N_SUB), rng.uniform(0.5, 2.0, N_SUB)
        parts.append(SlopeNoise(xx, yy, 0.3 * np.sqrt(xx * yy) * rng.uniform(-1, 1, N_SUB)))
    cn = sla.block_diag(*[p.to_sparse().toarray() for p in parts])
    u = np.zeros((m, 3 * N_WFS))  # per-WFS orthonormal "TT/focus" signatures
    for w in range(N_WFS):
        u[w * 2 * N_SUB : (w + 1) * 2 * N_SUB, 3 * w : 3 * w + 3] = np.linalg.qr(
            rng.standard_normal((2 * N_SUB, 3))
        )[0]
    f = np.eye(m) - u @ u.T
    d = f @ rng.standard_normal((m, N_LAYER))  # D̃ = F_TTF D
    cphi_inv = np.diag(rng.uniform(0.2, 1.0, N_LAYER))
    p = rng.standard_normal((N_DM, N_LAYER))

    def mc_of(keep):  # P R_K F_K, full width, zero columns for the lost WFS
        rows = np.concatenate([np.arange(w * 2 * N_SUB, (w + 1) * 2 * N_SUB) for w in keep])
        ck_inv = np.linalg.inv(cn[np.ix_(rows, rows)])
        dk = d[rows]
        rk = np.linalg.solve(dk.T @ ck_inv @ dk + cphi_inv, dk.T @ ck_inv)
        out = np.zeros((N_DM, m))
        out[:, rows] = p @ rk @ f[np.ix_(rows, rows)]
        return out

    r = np.linalg.solve(d.T @ np.linalg.inv(cn) @ d + cphi_inv, d.T @ np.linalg.inv(cn))
    w_all = whitening_matrix(parts, range(N_WFS))
    b_hat = w_all @ d @ r @ np.linalg.inv(w_all)
    off = np.cumsum([0, *sizes])
    blocks = {(a, b): b_hat[off[a] : off[a + 1], off[b] : off[b + 1]]
              for a in range(N_WFS) for b in range(a + 1)}  # fmt: skip
    return {"q": p @ r, "blocks": blocks, "parts": parts, "u": u, "sizes": sizes,
            "mc_of": mc_of, "b_hat": b_hat}  # fmt: skip


def _err(pb, mc, pattern):
    return degraded_factor_error(mc, pb["q"], pb["blocks"], pb["parts"], pb["u"], pb["sizes"],
                                 pattern)  # fmt: skip


def test_whitening_and_the_symmetric_slope_space_matrix(problem):
    w = whitening_matrix(problem["parts"], range(N_WFS))
    cn = sla.block_diag(*[p.to_sparse().toarray() for p in problem["parts"]])
    np.testing.assert_allclose(w.T @ w, np.linalg.inv(cn), rtol=1e-10, atol=1e-12)
    b = problem["b_hat"]
    np.testing.assert_allclose(b, b.T, atol=1e-10)  # B̂ = G N⁻¹ Gᵀ
    full = slope_space_block(problem["blocks"], range(N_WFS), range(N_WFS), problem["sizes"])
    np.testing.assert_allclose(full, b, atol=1e-12)


@pytest.mark.parametrize("keep", [(1, 2), (0, 2), (0, 1), (2,)])
def test_the_directly_solved_degraded_matrix_matches_its_factors(problem, keep):
    pattern = tuple(w in keep for w in range(N_WFS))
    mc = problem["mc_of"](keep)
    assert _err(problem, mc, pattern) < 1e-10
    assert missing_weight(mc, problem["sizes"], pattern) == 0.0


def test_wrong_matrices_are_rejected(problem):
    pattern = (False, True, True)
    nominal = problem["mc_of"]((0, 1, 2))
    other = problem["mc_of"]((0, 2))
    good = problem["mc_of"]((1, 2))
    assert _err(problem, nominal, pattern) > 0.1
    assert missing_weight(nominal, problem["sizes"], pattern) > 0.1
    assert _err(problem, other, pattern) > 0.1
    zeroed = nominal.copy()
    zeroed[:, : 2 * N_SUB] = 0.0  # the nominal with the lost WFS's columns zeroed
    assert _err(problem, zeroed, pattern) > 1e-3
    assert _err(problem, -good, pattern) == pytest.approx(2.0, rel=1e-9)
    assert _err(problem, 1.01 * good, pattern) == pytest.approx(0.01, rel=1e-6)
