"""The runner's own Ref-loop optimum (runner/ref_gain_checks.py) against independent
truths: impulse responses simulated in the time domain, the integrator's closed forms,
the brute-force minimum of the analytic cost; and the runner's NCPA model
(runner/ncpa_truth.py) against hand-evaluated terms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.config.models import IIRFilter, Integrator
from morfeo_calib.runner import ref_gain_checks as rg
from morfeo_calib.runner.ncpa_truth import lgs_coefficients


def _impulse_h2(controller, gain, delay, n=20000, ar=None):
    """Σ h² of the offset's response to a unit impulse at the measurement, simulated
    frame by frame (e = u − y delayed, y = C e)."""
    num, den = rg.controller_polynomials(controller, gain)
    u = np.zeros(n)
    u[0] = 1.0
    if ar is not None:
        u = lfilter([1.0], [1.0, -ar], u)
    y = np.zeros(n)
    e_hist, y_hist = np.zeros(num.size), np.zeros(den.size)
    for k in range(n):
        applied = y[k - delay] if k >= delay else 0.0
        e_hist = np.roll(e_hist, 1)
        e_hist[0] = u[k] - applied
        yk = (num @ e_hist - den[1:] @ y_hist[: den.size - 1]) / den[0]
        y_hist = np.roll(y_hist, 1)
        y_hist[0] = yk
        y[k] = yk
    return float(np.sum(y**2))


@pytest.mark.parametrize("gain,delay", [(0.1, 1), (0.1, 2), (0.3, 3), (0.02, 2)])
def test_h2_norm_equals_the_simulated_impulse_response(gain, delay):
    ctrl = Integrator(gain=gain)
    nq, char, _ = rg.loop_polynomials(ctrl, gain, delay)
    assert rg.h2_squared(nq, char) == pytest.approx(_impulse_h2(ctrl, gain, delay), rel=1e-6)
    if delay == 1:
        assert rg.h2_squared(nq, char) == pytest.approx(gain / (2 - gain), rel=1e-12)
    ar = 0.9
    got = (1 - ar**2) * rg.h2_squared(nq, np.convolve(char, [1.0, -ar]))
    want = (1 - ar**2) * _impulse_h2(ctrl, gain, delay, ar=ar)
    assert got == pytest.approx(want, rel=1e-6)


def test_iir_controller_polynomials_and_ramp_error():
    ctrl = IIRFilter(gain=0.2, zeros=(0.85, 0.45), poles=(1.0, 0.995))
    num, den = rg.controller_polynomials(ctrl, 0.2)
    z = np.exp(1j * np.array([0.1, 1.0, 2.5]))
    c_z = 0.2 * (z - 0.85) * (z - 0.45) / ((z - 1.0) * (z - 0.995))
    q = 1 / z
    assert np.allclose(np.polyval(num[::-1], q) / np.polyval(den[::-1], q), c_z)
    assert rg.ramp_error(Integrator(gain=0.01), 0.01, 2) == pytest.approx(100.0)
    assert math.isinf(rg.ramp_error(Integrator(gain=0.01, leak=0.99), 0.01, 2))
    # ε = (den/(1 − q))(1) / num(1) for the IIR: (1 − 0.995) / (0.2 · 0.15 · 0.55)
    assert rg.ramp_error(ctrl, 0.2, 2) == pytest.approx(0.005 / (0.2 * 0.15 * 0.55))


def _cfg(mini_cfg, **ref_gain):
    t = mini_cfg.ncpa.ref_gain.model_copy(update=ref_gain)
    return mini_cfg.model_copy(update={"ncpa": mini_cfg.ncpa.model_copy(update={"ref_gain": t})})


def test_optimum_of_noise_and_drift_is_the_brute_force_minimum(mini_cfg):
    """No TIQSA: J(g) = σ² ‖T‖² + (v/g)² (delay 2, ‖T‖² by the Lyapunov form checked
    above against simulated impulse responses), minimised by brute force on a fine grid,
    and the small-gain closed form (4 v²/σ²)^(1/3)."""
    cfg = _cfg(mini_cfg, tiqsa_rms_nm=0.0, ncpa_drift_nm_per_s=0.05)
    rate = 100.0
    model = rg.ref_loop_model(cfg, rate)
    v = 0.05e-9 / rate
    for sigma_nm in (10.0, 300.0, 30000.0):
        var = (sigma_nm * 1e-9) ** 2
        g = rg.runner_optimal_gain(model, var)
        # small gains, delay 2: ‖T‖² → g/2 (1 + O(g)): g* ≈ (4 v²/σ²)^(1/3)
        assert g == pytest.approx((4 * v * v / var) ** (1 / 3), rel=0.02)
        lg = np.linspace(math.log(g) - 0.5, math.log(g) + 0.5, 2001)
        j = [var * rg.h2_squared(*rg.loop_polynomials(Integrator(gain=1.0), math.exp(x), 2)[:2])
             + (v / math.exp(x)) ** 2 for x in lg]  # fmt: skip
        # the tabulated minimum refined by a parabola in ln g: within 1 %
        assert g == pytest.approx(math.exp(lg[int(np.argmin(j))]), rel=0.01)


def test_the_leak_limit_caps_the_gain_and_fainter_stars_get_lower_gains(mini_cfg):
    cfg = _cfg(mini_cfg, tiqsa_rms_nm=20.0, max_tiqsa_leak_nm=1.0)
    model = rg.ref_loop_model(cfg, 100.0)
    g_bright = rg.runner_optimal_gain(model, 1e-24)
    a = math.exp(-2 * math.pi * 0.1 / 100.0)
    leak = rg.cost_terms(Integrator(gain=1.0), g_bright, 2, 0.0, (20e-9) ** 2, a, 0.0)[1]
    assert leak == pytest.approx(1e-9, rel=1e-3)  # on the limit
    gains = [rg.runner_optimal_gain(model, (s * 1e-9) ** 2) for s in (1e2, 3e4, 1e5, 1e6)]
    assert gains[0] == pytest.approx(g_bright, rel=1e-9)  # still capped
    assert gains[0] > gains[1] > gains[2] > gains[3]


def test_runner_ncpa_model_by_hand(mini_cfg):
    """mini's terms at 60°, 45°, 95 km (h₀ = 90 km): Noll 5: 30 + 20 cos 60° = 40 nm;
    Noll 6: −10 sin 60° + 15 cos 90° = −8.66 nm; Noll 7: 12 cos 60° + 8 sin 45°;
    Noll 11: 5 + 0.8 · 5000 · 90000 / (95000 · 1000) nm."""
    basis = tuple(range(5, mini_cfg.ncpa.basis_max_noll + 1))
    h0 = mini_cfg.lgs.sodium_altitude_m
    c = lgs_coefficients(mini_cfg.ncpa, basis, 60.0, 45.0, 95000.0, h0) / 1e-9
    want = {5: 40.0, 6: -10 * math.sin(math.pi / 3), 7: 6.0 + 8 * math.sin(math.pi / 4),
            11: 5.0 + 0.8 * (95000 - h0) * h0 / (95000 * 1000.0)}  # fmt: skip
    for j, v in want.items():
        assert c[basis.index(j)] == pytest.approx(v, abs=1e-9)
    assert np.count_nonzero(c) == len(want)
