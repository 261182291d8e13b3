"""One delay rule for every stability figure (issue 30): the gate's radius, the analysis'
poles and the runner's command delay line agree, fractional delays included.

The independent truth is a time-domain simulation of the loop closed through the
runner's :class:`~morfeo_calib.control.filters.DelayLine`: the growth rate of its impulse
response is ``log`` of the closed loop's spectral radius.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.control.analysis import closed_loop_poles, closed_loop_radius, is_stable
from morfeo_calib.control.filters import DelayLine, DiscreteFilter
from morfeo_calib.control.multivariable import mode_poles
from morfeo_calib.control.transfer import TransferFunction, iir, integrator
from morfeo_calib.runner import algebraic_checks as ac

N_FRAMES = 1500
WINDOW = 100
#: Envelopes below this are not used (denormals lose the rate).
TINY = 1e-200


def impulse_growth_rate(controller: TransferFunction, delay_frames: float) -> float:
    """log |e| per frame of the loop's impulse response, run as the runner runs it: the
    residual of frame k is x[k] minus what the delay line applies during frame k, the
    command of frame k enters the delay line at its end (−∞: decayed below ``TINY``
    within two windows)."""
    ctrl = DiscreteFilter(controller, n_modes=1)
    line = DelayLine(delay_frames, 1)
    e = np.empty(N_FRAMES)
    acting = np.zeros(1)
    for k in range(N_FRAMES):
        x = 1.0 if k == 0 else 0.0
        e[k] = x - acting[0]
        acting = line.push(ctrl.step(np.array([e[k]])))
    env = np.max(np.abs(e).reshape(-1, WINDOW), axis=1)  # envelope per window
    ok = np.flatnonzero(env[2:] > TINY) + 2  # windows above the floating-point floor
    if ok.size == 0:
        return -math.inf
    j = int(ok[-1])
    return math.log(env[j] / env[1]) / ((j - 1) * WINDOW)


def same_roots(p: np.ndarray, q: np.ndarray, tol: float = 1e-9) -> bool:
    """The two root sets are equal as multisets (greedy nearest matching)."""
    rest = list(np.asarray(q, complex))
    if len(rest) != np.asarray(p).size:
        return False
    for z in np.asarray(p, complex):
        j = int(np.argmin([abs(z - w) for w in rest]))
        if abs(z - rest[j]) > tol:
            return False
        rest.pop(j)
    return True


def test_the_issue_example_half_frame_delay_is_unstable():
    """g = 0.9 on z^−2.5 = (z^−2 + z^−3)/2: z³ − z² + 0.45 z + 0.45 = 0 has |z| = 1.028
    (rounding the delay to 2 frames gave √0.9 = 0.949, "stable")."""
    r = ac.closed_loop_radius([0.9], [1.0, -1.0], 2.5)
    want = max(abs(np.roots([1.0, -1.0, 0.45, 0.45])))
    assert r == pytest.approx(want, rel=1e-12)
    assert r == pytest.approx(1.028, abs=5e-4)
    assert impulse_growth_rate(integrator(0.9), 2.5) > 0.02


def test_a_stable_fractional_loop_passes_the_gate(mini_cfg):
    """g = 0.65 on z^−2.6 is stable (rounding to 3 frames failed it): the gate's
    ``temporal_filters_ho_stability`` check passes, and the loop's impulse response
    decays in the runner's delay line."""
    ho = mini_cfg.loops.ho.model_copy(
        update={"delay_frames": 2.6, "controller": mini_cfg.loops.ho.controller.model_copy(
            update={"gain": 0.65})}
    )  # fmt: skip
    cfg = mini_cfg.model_copy(update={"loops": mini_cfg.loops.model_copy(update={"ho": ho})})
    tf = integrator(0.65)
    f = ac.Filter(tf.num, tf.den, np.array([0.5, 1.0]), ho.rate_hz, 2.6)
    checks = {c.name: c for c in ac.filter_checks(cfg, {"ho": f}, ac.AlgebraicThresholds())}
    stab = checks["temporal_filters_ho_stability"]
    assert stab.passed, stab
    assert stab.value == pytest.approx(max(abs(np.roots([1.0, -1.0, 0.26, 0.39]))))
    assert impulse_growth_rate(tf, 2.6) < -1e-3


CONTROLLERS = {
    "integrator": lambda g: integrator(g),
    "leaky": lambda g: integrator(g, 0.98),
    "seed_tt_iir": lambda g: iir(g, (0.85, 0.45), (1.0, 0.995)),
}
CASES = [
    (name, g, d)
    for name in CONTROLLERS
    for g in (0.15, 0.35, 0.5, 0.65, 0.8, 1.0, 1.3)
    for d in (1.0, 1.3, 1.5, 2.0, 2.4, 2.5, 2.6, 3.0, 3.5, 4.2)
]


@pytest.mark.parametrize(("name", "g", "d"), CASES)
def test_gate_analysis_and_runner_delay_line_agree(name, g, d):
    """Over a grid of (controller, gain, delay): the gate's radius is the analysis'
    largest pole modulus, and both call the loop stable exactly when the impulse
    response through the runner's delay line decays, at the rate log(radius)."""
    tf = CONTROLLERS[name](g)
    r_gate = ac.closed_loop_radius(tf.num, tf.den, d)
    poles = closed_loop_poles(tf, d)
    r_poles = float(np.max(np.abs(poles)))
    assert r_gate == pytest.approx(r_poles, rel=1e-12)
    assert closed_loop_radius(tf, d) == pytest.approx(r_poles, rel=1e-12)
    assert same_roots(mode_poles(tf, d, 1.0 + 0j), poles)
    if abs(r_poles - 1.0) < 2e-3:
        pytest.skip("too close to the stability limit for a 1500-frame simulation")
    rate = impulse_growth_rate(tf, d)
    assert (rate < 0) == (r_gate < 1.0) == is_stable(tf, d)
    if math.isfinite(rate):
        assert rate == pytest.approx(math.log(r_poles), rel=0.05, abs=2e-3)


def test_complex_mode_gain_is_the_scalar_rule_at_a_complex_scale():
    """A mode of complex loop gain λ (multivariable analysis) has the poles of
    A + λ·B with the same interpolated plant: for the integrator on z^−1.5 =
    (z⁻¹ + z⁻²)/2, 1 − z⁻¹ + λg(z⁻¹ + z⁻²)/2 = 0, i.e. z² + (λg/2 − 1) z + λg/2 = 0."""
    g, lam = 0.4, 0.9 * np.exp(0.3j)
    p = mode_poles(integrator(g), 1.5, lam)
    want = np.roots([1.0, -1.0 + lam * g / 2, lam * g / 2])
    assert same_roots(p, want)
    assert closed_loop_radius(integrator(g), 1.5, lam) == pytest.approx(max(abs(want)))


def test_an_ill_posed_algebraic_loop_has_infinite_radius():
    # d = 0 and C = −1 (b₀ = −1): 1 + C·z⁰ = 0, no loop at all
    tf = TransferFunction(np.array([-1.0]), np.array([1.0]))
    assert math.isinf(ac.closed_loop_radius(tf.num, tf.den, 0.0))
    assert not is_stable(tf, 0.0)
