"""Multirate complementary filter of seed Appendix B, and the naive on-arrival scheme."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.control.filters import DelayLine
from morfeo_calib.control.transfer import integrator
from morfeo_calib.multirate.complementary import (
    ComplementaryFilter,
    NaiveMultirate,
    beat_period_frames,
    differential_tracking_error,
    period_ratio,
    simulate_multirate,
)

WEIGHTS = (1 / 3, 1 / 3, 1 / 3)  # uniform NGS triplet
PERIODS = (3, 5)  # slow sensors at 3 and 5 fast frames
G_FAST, G_TRACK, DELAY = 0.3, 0.05, 2


def test_acceptance_complementary_nulls_the_differential_error_naive_does_not():
    """ACCEPTANCE: static biases on every sensor, static disturbance, two modes.

    After convergence the complementary filter's beat-period barycentric estimate
    W_f⟨y_f⟩ + Σ W_i⟨y_i⟩ is zero (≤ 1e-9); the naive scheme leaves a finite bias.
    """
    biases = np.array([[0.2, -0.1], [-0.3, 0.05], [0.5, 0.4]])  # [sensor, mode]
    x = np.array([1.0, -2.0])
    n = 2000
    comp = ComplementaryFilter(integrator(G_FAST), PERIODS, WEIGHTS, G_TRACK, n_modes=2)
    naive = NaiveMultirate(integrator(G_FAST), PERIODS, WEIGHTS, n_modes=2)
    run_c = simulate_multirate(comp, x, biases, DELAY, n)
    run_n = simulate_multirate(naive, x, biases, DELAY, n)
    err_c = differential_tracking_error(run_c, WEIGHTS, PERIODS)
    err_n = differential_tracking_error(run_n, WEIGHTS, PERIODS)
    assert np.max(np.abs(err_c)) <= 1e-9
    assert np.min(np.abs(err_n)) > 1e-2
    # Converged: the previous beat period gives the same figures.
    p = beat_period_frames(PERIODS)
    assert p == 15
    shorter = simulate_multirate(
        ComplementaryFilter(integrator(G_FAST), PERIODS, WEIGHTS, G_TRACK, n_modes=2),
        x,
        biases,
        DELAY,
        n - p,
    )
    assert np.max(np.abs(differential_tracking_error(shorter, WEIGHTS, PERIODS))) <= 1e-9
    # The naive scheme's kick-and-drift ripple on the command is the larger one.
    assert np.all(np.ptp(run_n.command[-p:], axis=0) > 3 * np.ptp(run_c.command[-p:], axis=0))


def test_without_biases_the_residual_goes_to_zero():
    comp = ComplementaryFilter(integrator(G_FAST), PERIODS, WEIGHTS, G_TRACK)
    run = simulate_multirate(comp, np.array([1.5]), np.zeros(3), DELAY, 1500)
    assert np.max(np.abs(run.residual[-30:])) < 1e-9
    assert np.max(np.abs(run.command[-30:] - 1.5)) < 1e-9


def test_filter_is_the_seed_shared_double_integrator():
    """U = C_f/(1 − z⁻¹)·([(1 + g W_f) − z⁻¹] y_f + Σ g W_i N_i y_i,stuffed) (seed App. B)."""
    rng = np.random.default_rng(5)
    n = 120
    y_f = rng.standard_normal(n)
    y_s = rng.standard_normal((n, 2))
    stuffed = np.zeros_like(y_s)
    comp = ComplementaryFilter(integrator(G_FAST), PERIODS, WEIGHTS, G_TRACK)
    u = np.empty(n)
    for k in range(n):
        fresh = []
        for i, p in enumerate(PERIODS):
            if (k + 1) % p == 0:
                stuffed[k, i] = y_s[k, i]
                fresh.append(y_s[k, i : i + 1])
            else:
                fresh.append(None)
        u[k] = comp.step(y_f[k : k + 1], fresh)[0]
    wf, w1, w2 = WEIGHTS
    inner = lfilter([1 + G_TRACK * wf, -1.0], [1.0], y_f)
    inner += G_TRACK * (w1 * PERIODS[0] * stuffed[:, 0] + w2 * PERIODS[1] * stuffed[:, 1])
    want = lfilter([G_FAST], np.convolve([1.0, -1.0], [1.0, -1.0]), inner)
    np.testing.assert_allclose(u, want, rtol=1e-10, atol=1e-10)
    comp.reset()
    assert np.all(comp.offset == 0)


def test_naive_scheme_renormalises_over_the_delivering_sensors():
    naive = NaiveMultirate(integrator(1.0), (2,), (0.75, 0.25))
    # Fast only: ε = y_f; both: ε = 0.75 y_f + 0.25 y_s. Integrator with g = 1 accumulates.
    assert naive.step(np.array([2.0]), [None])[0] == pytest.approx(2.0)
    assert naive.step(np.array([2.0]), [np.array([6.0])])[0] == pytest.approx(2.0 + 3.0)


@pytest.mark.parametrize(
    ("periods", "weights"),
    [
        ((3,), (0.5, 0.4)),
        ((3,), (0.5, 0.5, 0.1)),
        ((0,), (0.5, 0.5)),
        ((0.5,), (0.5, 0.5)),
        ((3,), (1.2, -0.2)),
    ],
)
def test_bad_periods_or_weights_are_refused(periods, weights):
    with pytest.raises(ValueError):
        ComplementaryFilter(integrator(0.3), periods, weights, 0.05)


def test_non_integer_period_ratio_is_for_the_complementary_filter_only():
    # 6 ms / 4 ms: incommensurate periods fused on a common base period (lo_loop.py)
    assert ComplementaryFilter(integrator(0.3), (1.5,), (0.5, 0.5), 0.05).slow_periods_frames == (
        1.5,
    )
    with pytest.raises(ValueError):
        NaiveMultirate(integrator(0.3), (2.5,), (0.5, 0.5))


def test_incommensurate_periods_settle_on_the_weighted_average():
    """Base clock 2 ms; fast sensor every 2 base frames (4 ms), slow every 3 (6 ms): the
    slow frame enters at the first fast frame after its arrival with weight W·1.5. With
    static biases the pointing settles where the barycentric estimate over a beat period
    (12 ms) vanishes: the seed's zero differential tracking error (App. B)."""
    w = (0.6, 0.4)
    b_f, b_s, x = 0.3, -0.5, 1.0
    comp = ComplementaryFilter(integrator(0.3), (1.5,), w, 0.05)
    u_hist = [np.zeros(1)]  # fast-cycle delay of one cycle
    acc_s, n_s, fresh = 0.0, 0, None
    ys, yf = [], []
    for k in range(6000):  # base frames
        e = x - u_hist[0][0]
        acc_s += e
        n_s += 1
        if (k + 1) % 3 == 0:  # slow exposure ends
            fresh = acc_s / n_s + b_s
            acc_s, n_s = 0.0, 0
        if (k + 1) % 2 == 0:  # fast cycle: fast frame, fusion step
            y_f = e + b_f
            u = comp.step(np.array([y_f]), [None if fresh is None else np.array([fresh])])
            if fresh is not None:
                ys.append(fresh)
            fresh = None
            yf.append(y_f)
            u_hist = [u.copy()]
    # over the last beat periods: 3 fast frames and 2 slow frames each
    delta = w[0] * np.mean(yf[-300:]) + w[1] * np.mean(ys[-200:])
    assert abs(delta) < 1e-9
    # and not the fast sensor alone: the pointing is between the two biases' targets
    assert abs(np.mean(yf[-300:])) > 0.1


def test_step_and_simulation_checks():
    comp = ComplementaryFilter(integrator(0.3), (3,), (0.5, 0.5), 0.05)
    with pytest.raises(ValueError, match="slow sensor"):
        comp.step(np.zeros(1), [None, None])
    with pytest.raises(ValueError):
        ComplementaryFilter(integrator(0.3), (3,), (0.5, 0.5), 0.0)
    with pytest.raises(ValueError, match="below one frame"):
        simulate_multirate(comp, np.zeros(1), np.zeros(2), 0.5, 10)
    run = simulate_multirate(comp, np.zeros(1), np.zeros(2), 1, 2)
    with pytest.raises(ValueError, match="beat period"):
        differential_tracking_error(run, (0.5, 0.5), (3,))


def base_clock_run(periods, weights, biases, x, delay, n_fast, g_fast=0.3, g_track=0.05):
    """The runner's view (lo_loop.py) of one mode: a base clock of q ticks per fast frame
    (q the common denominator of the periods), the command changing only at fast-frame
    ends (through the delay line, in fast frames), slow sensor i exposing p_i = N_i·q
    ticks and its frame waiting for the next fusion step. Returns the residual per fast
    frame and the slow frames fused."""
    ratios = [Fraction(n).limit_denominator(1000) for n in periods]
    q = math.lcm(*(r.denominator for r in ratios))
    ticks = [int(r * q) for r in ratios]
    comp = ComplementaryFilter(integrator(g_fast), periods, weights, g_track)
    line = DelayLine(delay, 1)
    acting = np.zeros(1)
    acc = [0.0] * len(ticks)
    count = [0] * len(ticks)
    fresh: list = [None] * len(ticks)
    e_out, fused = [], []
    for tick in range(n_fast * q):
        e = x - acting[0]
        for i, p in enumerate(ticks):
            acc[i] += e
            count[i] += 1
            if (tick + 1) % p == 0:  # exposure ends
                fresh[i] = acc[i] / count[i] + biases[i + 1]
                acc[i], count[i] = 0.0, 0
        if (tick + 1) % q == 0:  # end of the fast frame: fast frame, fusion step
            ys = [None if f is None else np.array([f]) for f in fresh]
            fused.append([np.nan if f is None else f for f in fresh])
            acting = line.push(comp.step(np.array([e + biases[0]]), ys))
            fresh = [None] * len(ticks)
            e_out.append(e)
    return np.array(e_out), np.array(fused)


@pytest.mark.parametrize(
    ("periods", "weights", "delay"),
    [
        ((1.5,), (0.5, 0.5), 1),  # the issue's case: 6 ms against 4 ms
        ((1.5,), (0.6, 0.4), 2.5),  # fractional plant delay too
        ((2.5, 4 / 3), (0.5, 0.3, 0.2), 2),
        ((3, 5), WEIGHTS, DELAY),  # integer periods: unchanged
    ],
)
def test_rational_slow_periods_are_the_base_clock_runner(periods, weights, delay):
    """Issue 30: simulate_multirate with N = p/q is, frame by frame, the loop run on a
    base clock q times faster (the runner's multirate model); the steady state then has
    the mean residual −Σ W_i b_i that Δ = 0 (seed App. B) requires."""
    biases = np.array([0.3, -0.5, 0.2][: len(periods) + 1])
    x, n = 1.0, 3000
    comp = ComplementaryFilter(integrator(0.3), periods, weights, 0.05)
    run = simulate_multirate(comp, np.array([x]), biases, delay, n)
    want_e, want_slow = base_clock_run(periods, weights, biases, x, delay, n)
    np.testing.assert_allclose(run.residual[:, 0], want_e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.slow[:, :, 0], want_slow, rtol=0, atol=1e-12)
    p = beat_period_frames(periods)
    assert all(p % period_ratio(n_i).numerator == 0 for n_i in periods)
    mean_e = float(np.mean(run.residual[-p:, 0]))
    assert mean_e == pytest.approx(-float(np.dot(weights, biases)), abs=1e-9)
    assert np.max(np.abs(differential_tracking_error(run, weights, periods))) <= 1e-9


def test_the_issue_case_n_1_5_mean_residual():
    """N = 1.5, W = (0.5, 0.5), biases (0.3, 0.5): Δ = 0 ⇒ ⟨e⟩ = −(0.15 + 0.25) = −0.400
    (the simulation that delivered every 3 frames a 3-frame sum divided by 1.5 settled
    at −0.275)."""
    comp = ComplementaryFilter(integrator(0.3), (1.5,), (0.5, 0.5), 0.05)
    run = simulate_multirate(comp, np.array([1.0]), np.array([0.3, 0.5]), 2, 4000)
    assert beat_period_frames((1.5,)) == 3
    assert np.mean(run.residual[-3:, 0]) == pytest.approx(-0.4, abs=1e-9)
    assert np.sum(~np.isnan(run.slow[-3:, 0, 0])) == 2  # two 6 ms frames per 12 ms


@pytest.mark.parametrize("period", [0.5, math.pi, 1 + 1e-7, float("nan")])
def test_slow_periods_without_a_beat_period_are_refused(period):
    with pytest.raises(ValueError, match="slow period"):
        ComplementaryFilter(integrator(0.3), (period,), (0.5, 0.5), 0.05)
    with pytest.raises(ValueError):
        beat_period_frames((period,))


def test_period_ratio_of_configured_rates():
    assert period_ratio(500 / 83.33333333333333) == 6
    assert period_ratio(1.5) == Fraction(3, 2)
    assert beat_period_frames((1.5, 2.5)) == 15
