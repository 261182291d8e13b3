"""Closed-loop analysis (control/analysis.py) against closed forms and brute force."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from morfeo_calib.config.models import Loops
from morfeo_calib.control.adapters import analyze_loops
from morfeo_calib.control.analysis import (
    LoopAnalysis,
    analyze,
    closed_loop_poles,
    frequency_responses,
    is_stable,
    max_stable_gain,
    noise_transfer,
    open_loop,
    rejection_bandwidth_hz,
    rejection_transfer,
    robust_gain_intervals,
    sensitivity_peak,
    stable_gain_intervals,
)
from morfeo_calib.control.transfer import iir, integrator

SEED_IIR = ((0.85, 0.45), (1.0, 0.995))
W_DENSE = np.linspace(1e-9, np.pi, 200_001)


def brute_peak(c, d, k=1.0):
    """‖S‖∞ on a dense grid, +∞ when the loop is unstable."""
    if np.max(np.abs(closed_loop_poles(c, d, k))) >= 1:
        return np.inf
    lv = k * open_loop(c, d)(np.exp(1j * W_DENSE))
    return float(np.max(np.abs(1.0 / (1.0 + lv))))


def root_bisect_boundary(c, d, k_stable, k_unstable):
    """Independent stability boundary: bisection on the closed-loop pole modulus."""
    for _ in range(80):
        k = 0.5 * (k_stable + k_unstable)
        if np.max(np.abs(closed_loop_poles(c, d, k))) < 1:
            k_stable = k
        else:
            k_unstable = k
    return 0.5 * (k_stable + k_unstable)


@pytest.mark.parametrize("d", [1, 2, 3, 4])
def test_acceptance_integrator_max_stable_gain_is_exact(d):
    """ACCEPTANCE: g_max = 2 sin(π / (2(2d − 1))) for C = g/(1 − z⁻¹), plant z⁻ᵈ."""
    want = 2.0 * math.sin(math.pi / (2 * (2 * d - 1)))
    got = max_stable_gain(integrator(0.1), d)
    assert got == pytest.approx(want, abs=1e-6)
    assert got == pytest.approx(want, rel=1e-12)
    assert is_stable(integrator(want * (1 - 1e-6)), d)
    assert not is_stable(integrator(want * (1 + 1e-6)), d)


def test_s_plus_n_is_one_and_dc_values():
    c = iir(0.4, *SEED_IIR)
    r = frequency_responses(c, 2, 500.0)
    np.testing.assert_allclose(r["rejection"] + r["noise"], 1.0, atol=1e-12)
    assert r["freq_hz"][0] == 0 and r["freq_hz"][-1] == pytest.approx(250.0)
    assert abs(r["rejection"][0]) == 0.0 and r["noise"][0] == pytest.approx(1.0)
    z = np.exp(1j * np.array([0.3, 1.1, 2.9]))
    lv = open_loop(c, 2)(z)
    np.testing.assert_allclose(rejection_transfer(c, 2)(z), 1 / (1 + lv), rtol=1e-12)
    np.testing.assert_allclose(noise_transfer(c, 2)(z), lv / (1 + lv), rtol=1e-12)


def test_one_frame_integrator_closed_forms():
    """d = 1: S = (1 − z⁻¹)/(1 − a z⁻¹), a = 1 − g, with every figure in closed form."""
    g = 0.5
    a = 1.0 - g
    res = analyze(integrator(g), 1, 500.0)
    assert res.sensitivity_peak == pytest.approx(2.0 / (2.0 - g), rel=1e-12)
    assert res.sensitivity_peak_frequency_hz == pytest.approx(250.0)
    assert res.max_stable_gain == pytest.approx(2.0, rel=1e-12)
    assert res.gain_margin_factor == pytest.approx(2.0 / g, rel=1e-12)
    assert res.phase_crossover_frequency_hz == pytest.approx(250.0)
    w_c = 2.0 * math.asin(g / 2.0)  # |g/(z − 1)| = 1
    assert res.phase_margin_deg == pytest.approx(90.0 - math.degrees(w_c) / 2.0, abs=1e-7)
    assert res.gain_crossover_frequency_hz == pytest.approx(w_c * 500 / (2 * math.pi), rel=1e-9)
    w_bw = math.acos((a * a - 3.0) / (2.0 * a - 4.0))  # |S|² = 1/2
    assert res.rejection_bandwidth_hz == pytest.approx(w_bw * 500 / (2 * math.pi), rel=1e-9)
    # ‖S‖∞ = 2/(2 − g) < 2 ⟺ g < 1.
    (iv,) = robust_gain_intervals(integrator(g), 1)
    assert iv[0] == 0.0 and iv[1] == pytest.approx(1.0, rel=1e-9)


def test_leaky_integrator_two_frames_is_stable_up_to_gain_one():
    # z² − λ z + k: complex poles of modulus √k, so the limit is k = 1 for any leak λ.
    for leak in (1.0, 0.9, 0.5):
        assert max_stable_gain(integrator(0.2, leak), 2) == pytest.approx(1.0, rel=1e-12)


def test_zero_delay_integrator_is_unconditionally_stable():
    res = analyze(integrator(0.3), 0, 500.0)
    assert res.stable and math.isinf(res.max_stable_gain) and math.isinf(res.gain_margin_db)
    assert stable_gain_intervals(integrator(0.3), 0) == ((0.0, math.inf),)
    assert res.sensitivity_peak == pytest.approx(1.0 / 1.15, rel=1e-12)  # 2/(2+g) at Nyquist


@pytest.mark.parametrize(
    ("c", "d"),
    [
        (iir(1.0, *SEED_IIR), 2),
        (iir(1.0, *SEED_IIR), 3),
        (integrator(1.0), 2.5),
        (integrator(1.0, 0.8), 3.3),
    ],
)
def test_stability_boundary_matches_root_bisection(c, d):
    ivs = stable_gain_intervals(c, d)
    assert len(ivs) == 1 and ivs[0][0] == 0.0
    k_max = ivs[0][1]
    assert k_max == pytest.approx(root_bisect_boundary(c, d, 0.05, 3.0), rel=1e-9)


@pytest.mark.parametrize(
    ("c", "d"),
    [
        (integrator(0.25), 3),
        (integrator(0.3), 2),
        (integrator(0.4, 0.95), 2.5),
        (iir(0.4, *SEED_IIR), 2),
        (iir(0.4, *SEED_IIR), 3),
        (iir(0.1, *SEED_IIR), 3),
    ],
)
def test_sensitivity_peak_matches_dense_grid(c, d):
    assert sensitivity_peak(c, d) == pytest.approx(brute_peak(c, d), rel=1e-7)


def test_unstable_loop_has_infinite_peak():
    c = integrator(0.8)
    assert sensitivity_peak(c, 3) == math.inf
    res = analyze(c, 3, 500.0)
    assert not res.stable
    assert res.max_stable_gain == pytest.approx(2 * math.sin(math.pi / 10), rel=1e-12)
    assert res.gain_margin_factor < 1 and res.gain_margin_db < 0
    assert math.isnan(res.robust_gain_min)


@pytest.mark.parametrize(
    ("c", "d"), [(integrator(0.25), 3), (iir(0.4, *SEED_IIR), 2), (iir(0.4, *SEED_IIR), 3)]
)
def test_robust_interval_edges_are_where_the_peak_reaches_two(c, d):
    ivs = robust_gain_intervals(c, d)
    assert ivs
    shape = c.scaled(1.0 / c.gain)
    for lo, hi in ivs:
        for edge, inside, outside in (
            (hi, hi * (1 - 1e-5), hi * (1 + 1e-5)),
            (lo, lo * (1 + 1e-5), lo * (1 - 1e-5)),
        ):
            if edge == 0.0:
                assert brute_peak(shape, d, 1e-6) < 2
                continue
            assert sensitivity_peak(shape, d, edge) == pytest.approx(2.0, abs=1e-6)
            assert brute_peak(shape, d, inside) < 2 < brute_peak(shape, d, outside)


def test_seed_iir_robust_gains_have_a_lower_bound():
    """The near-double integrator needs enough gain: small gains give ‖S‖∞ > 2."""
    ivs = robust_gain_intervals(iir(0.4, *SEED_IIR), 2)
    nominal = [iv for iv in ivs if iv[0] < 0.4 < iv[1]]
    assert len(nominal) == 1 and nominal[0][0] > 0.05
    assert sensitivity_peak(iir(0.02, *SEED_IIR), 2) > 2


def test_bandwidth_is_zero_when_leak_keeps_dc_rejection_above_minus_3db():
    # |S(0)| = (1 − λ)/(1 − λ + g) = 0.9/1.0 ≥ 1/√2.
    assert rejection_bandwidth_hz(integrator(0.1, leak=0.1), 1, 500.0) == 0.0


def test_analysis_record_and_json():
    res = analyze(integrator(0.25), 3, 500.0)
    assert isinstance(res, LoopAnalysis)
    doc = res.to_dict()
    json.dumps(doc, allow_nan=False)
    for key in (
        "rate_hz",
        "sensitivity_peak_frequency_hz",
        "gain_margin_db",
        "phase_margin_deg",
        "rejection_bandwidth_hz",
    ):
        assert key in doc
    assert doc["lower_gain_margin_db"] is None  # stable down to zero gain
    assert doc["robust_gain_intervals"][0][0] == 0.0
    assert res.robust_gain_min <= res.gain <= res.robust_gain_max
    with pytest.raises(ValueError):
        analyze(integrator(0.25), 3, -1.0)
    with pytest.raises(ValueError):
        robust_gain_intervals(integrator(0.25), 3, s_max=1.0)


def test_default_loops():
    res = analyze_loops(Loops())
    assert set(res) == {"ho", "lo_tip_tilt", "lo_focus", "ref"}
    assert res["ho"].sensitivity_peak == pytest.approx(1.8383, abs=1e-4)
    assert res["ho"].max_stable_gain == pytest.approx(2 * math.sin(math.pi / 10), rel=1e-12)
    assert res["lo_focus"].max_stable_gain == pytest.approx(1.0, rel=1e-12)
    for a in res.values():
        assert a.stable and a.sensitivity_peak < 2


def test_no_rejection_bandwidth_for_an_unstable_loop():
    """Issue 30: the −3 dB bandwidth of an unstable closed loop is NaN (None in JSON); just
    below the stability limit (g_max = 2 sin(π/10) on z⁻³) it is a finite frequency."""
    import math

    from morfeo_calib.control.analysis import analyze, rejection_bandwidth_hz
    from morfeo_calib.control.transfer import integrator

    g_max = 2 * math.sin(math.pi / 10)
    assert math.isnan(rejection_bandwidth_hz(integrator(1.01 * g_max), 3, 500.0))
    a = analyze(integrator(1.01 * g_max), 3, 500.0)
    assert not a.stable and a.to_dict()["rejection_bandwidth_hz"] is None
    bw = rejection_bandwidth_hz(integrator(0.99 * g_max), 3, 500.0)
    assert 0 < bw < 250.0
