"""Time-domain closed loop (control/simulate.py) against the transfer functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.control.analysis import noise_transfer, rejection_transfer
from morfeo_calib.control.filters import gain_ramp
from morfeo_calib.control.simulate import (
    fit_sinusoid_amplitude,
    settling_frames,
    simulate_closed_loop,
)
from morfeo_calib.control.transfer import iir, integrator


@pytest.mark.parametrize(
    ("c", "d"),
    [
        (integrator(0.25), 3),
        (iir(0.4, (0.85, 0.45), (1.0, 0.995)), 2),
        (integrator(0.3), 0),  # algebraic loop, solved exactly
        (integrator(0.3, 0.98), 1.4),  # fractional delay
        (integrator(0.3), 0.5),  # fractional delay below one frame: algebraic
    ],
)
def test_residual_is_s_times_disturbance_minus_n_times_noise(c, d):
    rng = np.random.default_rng(7)
    x = rng.standard_normal((400, 3))
    n = 0.3 * rng.standard_normal((400, 3))
    run = simulate_closed_loop(c, d, x, noise=n)
    s, nt = rejection_transfer(c, d), noise_transfer(c, d)
    want = lfilter(s.num, s.den, x, axis=0) - lfilter(nt.num, nt.den, n, axis=0)
    np.testing.assert_allclose(run.residual, want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(run.correction, x - run.residual, atol=1e-12)
    np.testing.assert_allclose(run.measurement, run.residual + n, atol=1e-15)


def test_integrator_difference_equation_with_ramped_gain():
    g = 0.4
    sched = gain_ramp(1.0, 10, 30)
    x = np.ones(30)
    run = simulate_closed_loop(integrator(g), 2, x, gain_scale=sched)
    cmd = np.zeros(30)  # c[k] = c[k−1] + g·s[k]·(x − c[k−2])
    for k in range(30):
        e = 1.0 - (cmd[k - 2] if k >= 2 else 0.0)
        cmd[k] = (cmd[k - 1] if k >= 1 else 0.0) + g * sched[k] * e
    np.testing.assert_allclose(run.command[:, 0], cmd, atol=1e-14)


def test_gain_ramp_tames_the_closure_transient():
    """Closing at 90 % of the stability limit: a 100-frame ramp removes the overshoot."""
    g = 0.9 * 2 * math.sin(math.pi / 10)
    n = 600
    x = np.ones(n)
    abrupt = simulate_closed_loop(integrator(g), 3, x)
    ramped = simulate_closed_loop(integrator(g), 3, x, gain_scale=gain_ramp(1.0, 100, n))
    assert np.max(abrupt.command) > 1.5
    assert np.max(ramped.command) < 1.1
    assert abs(ramped.residual[-1, 0]) < 1e-6


def test_settling_and_fit_helpers():
    assert settling_frames(integrator(0.25), 1, 1e-6) == 1 + math.ceil(
        math.log(1e-6) / math.log(0.75)
    )
    with pytest.raises(ValueError, match="unstable"):
        settling_frames(integrator(0.8), 3)
    k = np.arange(1000)[:, None]
    sig = 0.7 * np.sin(2 * np.pi * 12.3 / 500 * k + 0.4)
    assert fit_sinusoid_amplitude(sig, 12.3, 500.0)[0] == pytest.approx(0.7, rel=1e-12)


def test_shape_checks():
    with pytest.raises(ValueError):
        simulate_closed_loop(integrator(0.2), 2, np.ones((10, 2)), noise=np.ones((10, 3)))
    with pytest.raises(ValueError):
        simulate_closed_loop(integrator(0.2), 2, np.ones(10), gain_scale=np.ones(9))
