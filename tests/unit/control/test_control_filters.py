"""Filter stepper, gain ramp and POLC steady state (control/filters.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.control.filters import (
    DiscreteFilter,
    gain_ramp,
    polc_steady_state_correction,
    polc_steady_state_gain,
    polc_update,
    wiener_steady_state_gain,
)
from morfeo_calib.control.transfer import iir, integrator


def test_stepper_reproduces_lfilter_on_many_modes():
    rng = np.random.default_rng(1)
    h = iir(0.4, (0.85, 0.45), (1.0, 0.995))
    x = rng.standard_normal((300, 7))
    f = DiscreteFilter(h, n_modes=7)
    y = f.run(x)
    np.testing.assert_allclose(y, lfilter(h.num, h.den, x, axis=0), rtol=1e-11, atol=1e-11)
    # Continuing from the state equals filtering the concatenation.
    y2 = f.run(x[:50])
    full = lfilter(h.num, h.den, np.concatenate([x, x[:50]]), axis=0)
    np.testing.assert_allclose(y2, full[300:], rtol=1e-11, atol=1e-11)


def test_per_mode_coefficients_and_free_response():
    gains = np.array([0.1, 0.5, 1.0])
    num = gains[None, :]
    den = np.array([[1.0, 1.0, 1.0], [-1.0, -0.9, -0.5]])
    f = DiscreteFilter(num, den)
    assert f.n_modes == 3
    x = np.array([1.0, 2.0, -1.0])
    y0 = f.step(x)
    np.testing.assert_allclose(y0, gains * x)
    # Free response: what the next output is with zero input, c[k] = λ c[k−1].
    np.testing.assert_allclose(f.free_response(), -den[1] * y0)
    np.testing.assert_allclose(f.step(0.0), -den[1] * y0)
    np.testing.assert_allclose(f.direct_gain, gains)
    f.reset()
    np.testing.assert_allclose(f.free_response(), 0.0)


def test_pure_gain_filter_has_no_state():
    f = DiscreteFilter(np.array([2.0]), np.array([1.0]), n_modes=2)
    np.testing.assert_allclose(f.step([1.0, 3.0]), [2.0, 6.0])
    np.testing.assert_allclose(f.free_response(), [0.0, 0.0])


def test_stepper_refuses_bad_shapes():
    with pytest.raises(ValueError):
        DiscreteFilter(np.ones((2, 3)), np.ones((2, 4)))
    with pytest.raises(ValueError):
        DiscreteFilter(np.ones(2), np.array([0.0, 1.0]))
    with pytest.raises(ValueError):
        DiscreteFilter(integrator(0.1), np.array([1.0]))
    with pytest.raises(ValueError):
        DiscreteFilter(np.ones((2, 3)), np.ones(2), n_modes=4)


def test_gain_ramp():
    g = gain_ramp(0.5, 4, 7, start_gain=0.1)
    np.testing.assert_allclose(g, [0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(gain_ramp(0.3, 0, 3), [0.3, 0.3, 0.3])
    with pytest.raises(ValueError):
        gain_ramp(0.3, -1, 3)


def _mmse_problem(n_slopes=12, n_modes=5, seed=3):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n_slopes, n_modes))
    c_phi = np.diag(rng.uniform(0.5, 2.0, n_modes))
    c_n = np.diag(rng.uniform(0.1, 1.0, n_slopes))
    cni = np.linalg.inv(c_n)
    r = np.linalg.solve(d.T @ cni @ d + np.linalg.inv(c_phi), d.T @ cni)
    return d, c_phi, c_n, r


def test_polc_perfect_model_steady_state_is_cphi_dt_cn_inv():
    """Seed Eq. (final_result): with D_DM = D, P = I and MMSE R, T_ss = C_Φ Dᵀ C_n⁻¹."""
    d, c_phi, c_n, r = _mmse_problem()
    t = polc_steady_state_gain(np.eye(d.shape[1]), r, d)
    np.testing.assert_allclose(t, c_phi @ d.T @ np.linalg.inv(c_n), rtol=1e-9, atol=1e-12)


def test_polc_steady_state_correction_is_the_open_loop_estimate():
    rng = np.random.default_rng(4)
    d, _, _, r = _mmse_problem()
    p = rng.standard_normal((4, d.shape[1]))  # 4 DM commands from 5 layer modes
    d_dm = rng.standard_normal((d.shape[0], 4))
    g = polc_steady_state_correction(p, r, d_dm, d_true=d)
    np.testing.assert_allclose(g, p @ r @ d, rtol=1e-9, atol=1e-12)


def test_polc_diagonal_case_is_the_wiener_ratio_and_the_loop_converges_to_it():
    turb = np.array([4.0, 1.0, 0.25, 0.01])
    noise = np.array([0.01, 0.1, 1.0, 1.0])
    d = np.eye(4)
    r = np.diag(turb / (turb + noise))  # MMSE with D = I, diagonal C_Φ and C_n
    wiener = wiener_steady_state_gain(turb, noise)
    g = polc_steady_state_correction(np.eye(4), r, d)
    np.testing.assert_allclose(np.diag(g), wiener, rtol=1e-12)
    np.testing.assert_allclose(g - np.diag(np.diag(g)), 0.0, atol=1e-15)
    # Time domain: POLC integrator on a static disturbance φ, s = D(φ − c).
    phi = np.array([1.0, -2.0, 0.5, 3.0])
    c = np.zeros(4)
    for _ in range(400):
        c = polc_update(c, d @ (phi - c), np.eye(4), r, d, gain=0.3)
    np.testing.assert_allclose(c, wiener * phi, rtol=1e-10)


def test_polc_refuses_singular_h_and_bad_shapes():
    with pytest.raises(ValueError, match="singular"):
        polc_steady_state_gain(np.eye(3), np.eye(3), np.eye(3))
    with pytest.raises(ValueError):
        polc_steady_state_gain(np.eye(3), np.eye(3), np.eye(4))
    with pytest.raises(ValueError):
        wiener_steady_state_gain(np.array([0.0]), np.array([0.0]))
