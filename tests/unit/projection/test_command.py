"""Command matrix Π·P·R·F_TTF and POLC matrices."""

from __future__ import annotations

import numpy as np

from morfeo_calib.projection.command import (
    command_matrix,
    command_matrix_projected,
    polc_matrix,
    polc_steady_state,
)
from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.mmse import mmse_reconstructor
from morfeo_calib.tomography.ttf import TTFFilter


def _setup(seed=0):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-4, 4, (15, 2))
    noise = StackedNoise([SlopeNoise(1 + rng.random(15), 1 + rng.random(15), np.zeros(15))])
    d = rng.standard_normal((30, 12))
    prior = 1.0 / (1.0 + rng.random(12))
    p = rng.standard_normal((5, 12))
    pi = np.eye(5) + 0.05 * rng.standard_normal((5, 5))
    ttf = TTFFilter.from_centres([c])
    return d, noise, prior, p, pi, ttf


def test_command_matrix_equals_dense_product():
    d, noise, prior, p, pi, ttf = _setup()
    r, _ = mmse_reconstructor(d, noise, prior)
    u = ttf.basis()
    f_dense = np.eye(ttf.n_slopes) - u @ u.T
    mc = command_matrix(r, p=p, pi=pi, ttf=ttf)
    np.testing.assert_allclose(mc, pi @ p @ r @ f_dense, rtol=1e-10, atol=1e-12)
    r_before = r.copy()
    np.testing.assert_allclose(command_matrix(r, ttf=ttf), r_before @ f_dense, atol=1e-12)
    np.testing.assert_array_equal(r, r_before)  # R itself is not modified
    mp, diag = command_matrix_projected(d, noise, prior, p, pi=pi, ttf=ttf)
    np.testing.assert_allclose(mp, mc, rtol=1e-9, atol=1e-12)
    assert diag.residual < 1e-12


def test_polc_matrices():
    d, noise, prior, p, _, _ = _setup(1)
    r, _ = mmse_reconstructor(d, noise, prior)
    d_dm = np.random.default_rng(2).standard_normal((30, 5))
    h = polc_matrix(p, r, d_dm)
    np.testing.assert_allclose(h, np.eye(5) - p @ r @ d_dm, atol=1e-13)
    t = polc_steady_state(p, r, d_dm)
    np.testing.assert_allclose(t, np.linalg.inv(h) @ p @ r, rtol=1e-10, atol=1e-12)
