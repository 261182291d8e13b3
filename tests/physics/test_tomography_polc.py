"""Acceptance (seed Appendix C): with P = I and D_DM = D the POLC steady state is Cφ Dᵀ Cn⁻¹."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.projection.command import polc_steady_state
from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.mmse import (
    invert_prior_blocks,
    mmse_reconstructor,
    wiener_reconstructor,
)


def _system(seed, m_sub=(40, 35), sizes=(20, 15)):
    rng = np.random.default_rng(seed)
    parts = []
    for k in m_sub:
        xx, yy = 0.2 + rng.random(k), 0.2 + rng.random(k)
        parts.append(SlopeNoise(xx, yy, 0.5 * np.sqrt(xx * yy) * rng.uniform(-1, 1, k)))
    noise = StackedNoise(parts)
    d = rng.standard_normal((noise.n_slopes, sum(sizes)))
    blocks = []
    for s in sizes:
        a = rng.standard_normal((s, s))
        blocks.append(a @ a.T / s + 0.1 * np.eye(s))
    return d, noise, blocks


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polc_steady_state_is_cphi_dt_cn_inv(seed):
    d, noise, blocks = _system(seed)
    r, _ = mmse_reconstructor(d, noise, invert_prior_blocks(blocks))
    t_ss = polc_steady_state(None, r, d)
    from scipy.linalg import block_diag

    cphi = block_diag(*blocks)
    expect = cphi @ d.T @ noise.inverse_sparse().toarray()
    assert np.abs(t_ss - expect).max() <= 1e-8 * np.abs(expect).max()
    # with P = I explicitly, the same
    t_ss_p = polc_steady_state(np.eye(d.shape[1]), r, d)
    assert np.abs(t_ss_p - expect).max() <= 1e-8 * np.abs(expect).max()


@pytest.mark.parametrize("seed", [0, 1])
def test_command_and_polc_keep_the_seed_identity_and_close_a_unit_loop(seed):
    """Without F_TTF and Π (P = I, D_DM = D) the consistent pair (Mc, H) of
    command_and_polc is the seed's: H = I − R D and H⁻¹ Mc = Cφ Dᵀ Cn⁻¹ (Eq. final_result);
    and the loop it closes, H + Mc D_DM, is the identity (every mode at loop gain 1)."""
    from scipy.linalg import block_diag

    from morfeo_calib.projection.command import command_and_polc, polc_matrix

    d, noise, blocks = _system(seed)
    r, _ = mmse_reconstructor(d, noise, invert_prior_blocks(blocks))
    mc, h = command_and_polc(r, d)
    np.testing.assert_allclose(h, polc_matrix(None, r, d), atol=1e-12)
    expect = block_diag(*blocks) @ d.T @ noise.inverse_sparse().toarray()
    t_ss = np.linalg.solve(h, mc)
    assert np.abs(t_ss - expect).max() <= 1e-8 * np.abs(expect).max()
    np.testing.assert_allclose(h + mc @ d, np.eye(h.shape[0]), atol=1e-12)


def test_mmse_equals_wiener_on_a_block_layer_prior():
    d, noise, blocks = _system(5)
    from scipy.linalg import block_diag

    r, diag = mmse_reconstructor(d, noise, invert_prior_blocks(blocks))
    w = wiener_reconstructor(d, noise, block_diag(*blocks))
    assert np.abs(r - w).max() <= 1e-10 * np.abs(w).max()
    assert diag.residual < 1e-12 and diag.condition_estimate > 1
