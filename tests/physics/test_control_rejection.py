"""ACCEPTANCE: time-domain rejection of sinusoids agrees with |S(f)|.

Seed "Temporal Control Optimization" and Appendix A (tip-tilt IIR).

The loop is simulated frame by frame (controller stepper + pure-delay plant) and the
steady-state residual amplitude is fitted; it must match the analytic rejection
|S(e^{j2πf/fs})| within 1 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.control.analysis import frequency_responses, max_stable_gain
from morfeo_calib.control.simulate import simulate_closed_loop, sinusoid_rejection
from morfeo_calib.control.transfer import iir, integrator

RATE_HZ = 500.0
FREQS_HZ = [1.0, 5.0, 20.0, 40.0, 80.0, 150.0, 240.0]
SEED_IIR = ((0.85, 0.45), (1.0, 0.995))


@pytest.mark.parametrize(
    ("name", "controller", "d"),
    [
        ("HO integrator g=0.25, d=3", integrator(0.25), 3),
        ("IIR g=0.4, d=2", iir(0.4, *SEED_IIR), 2),
        ("IIR g=0.4, d=3", iir(0.4, *SEED_IIR), 3),
    ],
)
def test_acceptance_sinusoid_rejection_matches_s(name, controller, d):
    measured = sinusoid_rejection(controller, d, RATE_HZ, FREQS_HZ, n_periods=5)
    s = np.abs(frequency_responses(controller, d, RATE_HZ, np.array(FREQS_HZ))["rejection"])
    np.testing.assert_allclose(measured, s, rtol=0.01, err_msg=name)
    # Both attenuation and amplification are exercised.
    assert measured.min() < 0.1 and measured.max() > 1.2


@pytest.mark.parametrize("d", [1, 2, 3, 4])
def test_impulse_response_decays_below_and_grows_above_the_max_gain(d):
    """The analytic limit 2 sin(π/(2(2d−1))) separates decay from growth in time."""
    g_max = max_stable_gain(integrator(0.1), d)
    assert g_max == pytest.approx(2 * math.sin(math.pi / (2 * (2 * d - 1))), rel=1e-12)
    x = np.zeros(4000)
    x[0] = 1.0
    below = simulate_closed_loop(integrator(0.97 * g_max), d, x).residual[:, 0]
    above = simulate_closed_loop(integrator(1.03 * g_max), d, x).residual[:, 0]
    assert np.max(np.abs(below[-200:])) < 1e-6 * np.max(np.abs(below))
    assert np.max(np.abs(above[-200:])) > 1e3 * np.max(np.abs(above[:50]))
