"""LO gain optimiser against an independent brute force (issue 31).

Independent truth, written out here: the rejection S = 1/(1 + C z⁻ᵈ) and noise transfer
N = 1 − S evaluated from the controller's zeros, poles and gain as plain complex
products; stability from the roots of the characteristic polynomial in z; ‖S‖∞ on a
fine frequency grid; the residual variance as the plain frequency sum
Σ|S|² S_x Δf + σ_n² (1/π)∫|N|² dω; the best gain of a fine log grid over the gains
this brute force finds robust.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.control.lo_gain import (
    gain_from_pol,
    noise_floor,
    optimal_gain,
    pseudo_open_loop,
    welch_psd,
)
from morfeo_calib.control.simulate import simulate_closed_loop
from morfeo_calib.control.transfer import iir, integrator
from morfeo_calib.runner.windshake import WindshakeModel, tip_tilt_series
from morfeo_calib.units import ARCSEC

RATE = 500.0
DELAY = 2
S_MAX = 2.0
MAS = 1e-3 * ARCSEC
F = np.linspace(0.0, RATE / 2, 8193)
FAMILIES = {
    "iir": ((0.85, 0.45), (1.0, 0.995)),  # seed Appendix A
    "integrator": ((0.0,), (1.0,)),  # g/(1 − z⁻¹) = g·z/(z − 1)
}
W_FINE = np.concatenate([np.geomspace(1e-6, 1e-2, 2000), np.linspace(1e-2, np.pi, 30000)])


def _parts(zeros, poles, w):
    """D = Π(z − p) and Nz·z⁻ᵈ = Π(z − q)·z⁻ᵈ on ``w``: C = g·Nz/D, S = D/(D + g·Nz·z⁻ᵈ)."""
    z = np.exp(1j * np.asarray(w, dtype=float))
    d = np.prod([z - p for p in poles], axis=0)
    nz = np.prod([z - q for q in zeros], axis=0) if zeros else np.ones_like(z)
    return d, nz * z ** (-DELAY)


def _stable(zeros, poles, g):
    """Roots of z^d Π(z − p) + g Π(z − q) (polynomials in z) inside the unit circle."""
    a = np.concatenate([np.poly(poles), np.zeros(DELAY)])
    b = g * np.poly(zeros) if zeros else np.array([g])
    a[-b.size :] += b
    return bool(np.max(np.abs(np.roots(a))) < 1.0)


def _brute(zeros, poles, sx, sn, gains, chunk=64):
    """(J, robust) per gain, by the plain sums of the module docstring."""
    gains = np.asarray(gains, dtype=float)
    d_f, b_f = _parts(zeros, poles, W_FINE)
    d_p, b_p = _parts(zeros, poles, 2 * np.pi * F / RATE)
    dw, df = np.diff(W_FINE), np.diff(F)
    out_j = np.full(gains.size, math.inf)
    out_ok = np.zeros(gains.size, dtype=bool)
    for i in range(0, gains.size, chunk):
        g = gains[i : i + chunk, None]
        s_fine = d_f / (d_f + g * b_f)
        n2 = np.abs(1.0 - s_fine) ** 2
        nvg = np.sum(0.5 * (n2[:, 1:] + n2[:, :-1]) * dw, axis=1) / np.pi
        y = np.abs(d_p / (d_p + g * b_p)) ** 2 * sx
        turb = np.sum(0.5 * (y[:, 1:] + y[:, :-1]) * df, axis=1)
        ok = np.max(np.abs(s_fine), axis=1) < S_MAX
        ok &= np.array([_stable(zeros, poles, float(x)) for x in g[:, 0]])
        out_ok[i : i + chunk] = ok
        out_j[i : i + chunk] = np.where(ok, turb + sn * RATE / 2 * nvg, math.inf)
    return out_j, out_ok


def _lorentz(f0, rms, width):
    """One-sided Lorentzian line of ``rms`` [rad] and half-width ``width`` [Hz]."""
    shape = (width / np.pi) / ((F - f0) ** 2 + width**2)
    return rms**2 * shape / float(np.sum(0.5 * (shape[1:] + shape[:-1]) * np.diff(F)))


def _psds():
    ws = WindshakeModel((150 * MAS, 150 * MAS))(F)[:, 0]
    calm = WindshakeModel((30 * MAS, 30 * MAS), corner_hz=1.0)(F)[:, 0]

    def white(sigma_mas):  # noise PSD [rad²/Hz] of sigma per frame
        return (sigma_mas * MAS) ** 2 / (RATE / 2)

    return {
        "bright_windshake": (ws, white(0.2)),
        "faint_noise": (ws, white(25.0)),
        "vibration_line": (calm + _lorentz(27.0, 3 * MAS, 0.2), white(0.5)),
        "mixed": (ws + _lorentz(9.0, 4 * MAS, 0.3) + _lorentz(45.0, 2 * MAS, 0.3), white(5.0)),
    }


#: The project's LO tip-tilt IIR in the default run, the integrator behind ``test-heavy``.
CASES = [
    pytest.param(p, fam, marks=pytest.mark.heavy) if fam == "integrator" else (p, fam)
    for p in _psds()
    for fam in FAMILIES
]


@pytest.mark.slow
@pytest.mark.parametrize(("psd", "family"), CASES)
def test_optimal_gain_is_the_brute_force_best_and_robust(psd, family):
    sx, sn = _psds()[psd]
    zeros, poles = FAMILIES[family]
    ctrl = iir(1.0, zeros, poles) if family == "iir" else integrator(1.0)
    choice = optimal_gain(ctrl, DELAY, RATE, F, sx, sn, S_MAX)
    gains = np.geomspace(1e-3, 2.0, 2000)
    j, ok = _brute(zeros, poles, sx, sn, gains)
    assert ok.any()
    best = float(np.min(j))
    j_choice, ok_choice = _brute(zeros, poles, sx, sn, [choice.gain])
    assert ok_choice[0], (choice.gain, choice.robust_band)  # never outside the robust band
    assert j_choice[0] <= 1.01 * best
    assert choice.predicted_variance == pytest.approx(j_choice[0], rel=1e-3)
    lo, hi = choice.robust_band
    assert lo < choice.gain < hi and choice.sensitivity_peak < S_MAX
    # the brute force's robust gains are the band's (to the grid's resolution)
    inside = gains[ok]
    assert inside.max() == pytest.approx(hi, rel=0.01)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_the_faint_star_gets_a_lower_gain_than_the_bright_one(family):
    zeros, poles = FAMILIES[family]
    ctrl = iir(1.0, zeros, poles) if family == "iir" else integrator(1.0)
    p = _psds()
    bright = optimal_gain(ctrl, DELAY, RATE, F, *p["bright_windshake"], S_MAX)
    faint = optimal_gain(ctrl, DELAY, RATE, F, *p["faint_noise"], S_MAX)
    assert faint.gain < 0.8 * bright.gain
    assert faint.noise_term > bright.noise_term


@pytest.fixture(scope="module")
def telemetry():
    """The seed's IIR at gain 0.4 closing on windshake (150 mas per axis) + 2 mas noise."""
    ws = WindshakeModel((150 * MAS, 150 * MAS))
    x = tip_tilt_series(ws, 2**15, RATE, 4)[:, :1]
    n = np.random.default_rng(4).normal(0.0, 2.0 * MAS, x.shape)
    run = simulate_closed_loop(iir(0.4, *FAMILIES["iir"]), DELAY, x, n)
    return ws, x, n, run


@pytest.mark.slow
def test_pol_noise_floor_and_gain_from_telemetry(telemetry):
    ws, x, n, run = telemetry
    u = pseudo_open_loop(run.measurement, run.command, DELAY)
    np.testing.assert_allclose(u[8:], (x + n)[8:], atol=1e-9 * MAS)
    f, p = welch_psd(u[8:, 0], RATE)
    sn = noise_floor(f, p)
    assert sn * RATE / 2 == pytest.approx((2.0 * MAS) ** 2, rel=0.05)
    ctrl = iir(1.0, *FAMILIES["iir"])
    choice, _, _ = gain_from_pol(u[8:, 0], ctrl, DELAY, RATE, S_MAX)
    true = optimal_gain(ctrl, DELAY, RATE, F, ws(F)[:, 0], (2.0 * MAS) ** 2 / (RATE / 2), S_MAX)
    j, _ = _brute(*FAMILIES["iir"], ws(F)[:, 0], (2.0 * MAS) ** 2 / (RATE / 2), [choice.gain])
    assert j[0] <= 1.02 * true.predicted_variance


@pytest.mark.slow
def test_a_pol_with_the_wrong_delay_costs_residual_variance(telemetry):
    ws, x, n, run = telemetry
    ctrl = iir(1.0, *FAMILIES["iir"])
    sx, sn = ws(F)[:, 0], (2.0 * MAS) ** 2 / (RATE / 2)
    best = optimal_gain(ctrl, DELAY, RATE, F, sx, sn, S_MAX).predicted_variance
    cost = {}
    for d in (DELAY, DELAY + 1, DELAY - 1):
        u = pseudo_open_loop(run.measurement, run.command, d)[8:, 0]
        choice, _, _ = gain_from_pol(u, ctrl, DELAY, RATE, S_MAX)
        j, _ = _brute(*FAMILIES["iir"], sx, sn, [choice.gain])
        cost[d] = j[0] / best
    # measured: 1.00001 with the loop's delay, 1.050 (d + 1) and 1.025 (d − 1)
    assert cost[DELAY] < 1.01
    assert cost[DELAY + 1] > 1.02 and cost[DELAY - 1] > 1.02, cost
