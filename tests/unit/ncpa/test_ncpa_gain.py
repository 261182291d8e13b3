"""Ref gain optimisation (ncpa/gain.py) against analytic results: the white-noise gain of
an integrator with a one-frame delay is g/(2 − g), the ramp error 1/g, the TIQSA leak of
a slow loop the overlap of two Lorentzians, and the optimum of noise + ramp tracking
the minimiser of σ²·g/(2 − g) + (v/g)²."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from morfeo_calib.config.models import Integrator
from morfeo_calib.ncpa.axes import AxisOutOfRange
from morfeo_calib.ncpa.gain import (
    GainModel,
    lookup_gain,
    noise_gain,
    optimal_gain,
    ramp_error,
    tiqsa_leak_var,
)
from morfeo_calib.products.product import Dataset

NM = 1e-9
CTRL = Integrator(gain=0.01)


@pytest.mark.parametrize("g", [1e-4, 1e-3, 0.05, 0.3])
def test_noise_gain_and_ramp_error_of_an_integrator(g):
    assert noise_gain(CTRL, 1.0, g) == pytest.approx(g / (2 - g), rel=1e-4)
    assert ramp_error(CTRL, 1.0, g) == pytest.approx(1 / g, rel=1e-12)
    assert ramp_error(CTRL, 2.0, g) == pytest.approx(1 / g, rel=1e-12)


def test_a_leaky_integrator_does_not_track_a_drift():
    assert ramp_error(Integrator(gain=0.01, leak=0.99), 1.0, 0.01) == math.inf


def test_tiqsa_leak_of_a_slow_loop_is_the_lorentzian_overlap():
    """N ≈ 1/(1 + j f/f_b), f_b = g f_s / 2π: ∫Φ_t|N|² = σ_t² f_b/(f_b + f_c)."""
    rate, g = 100.0, 1e-3
    m = GainModel(0.0, 20 * NM, 0.1, 0.0, rate)
    fb = g * rate / (2 * math.pi)
    expected = (20 * NM) ** 2 * fb / (fb + 0.1)
    assert tiqsa_leak_var(CTRL, 1.0, g, m) == pytest.approx(expected, rel=0.02)


def test_optimum_of_noise_and_drift_is_the_analytic_one():
    sigma2, v = (10 * NM) ** 2, 0.002 * NM  # 10 nm per frame, 0.2 nm/s at 100 Hz
    m = GainModel(sigma2, 0.0, 0.1, v, 100.0)
    g, (noise, leak, track) = optimal_gain(CTRL, 1.0, m)
    exact = minimize_scalar(
        lambda lg: sigma2 * math.exp(lg) / (2 - math.exp(lg)) + (v / math.exp(lg)) ** 2,
        bounds=(math.log(1e-6), math.log(0.5)),
        method="bounded",
        options={"xatol": 1e-10},
    )
    assert g == pytest.approx(math.exp(exact.x), rel=2e-3)
    assert g == pytest.approx((4 * v * v / sigma2) ** (1 / 3), rel=0.01)  # small-g limit
    assert leak == 0.0 and track == pytest.approx(v / g, rel=1e-9)
    assert noise == pytest.approx(math.sqrt(sigma2 * g / (2 - g)), rel=1e-3)


def test_the_tiqsa_threshold_caps_the_gain():
    m = GainModel((1 * NM) ** 2, 20 * NM, 0.1, 0.01 * NM, 100.0)
    free, (_, leak_free, _) = optimal_gain(CTRL, 2.0, m)
    capped, (_, leak, _) = optimal_gain(CTRL, 2.0, m, max_leak_m=0.5 * leak_free)
    assert capped < free
    assert leak == pytest.approx(0.5 * leak_free, rel=1e-4)


class _P:
    def __init__(self):
        g = np.array([[2e-3, 1e-3], [1e-3, 5e-4], [1e-4, 5e-5]])
        self.datasets = {
            "r_magnitude": Dataset(np.array([16.0, 18.0, 20.0]), "mag", ("m",)),
            "frame_rate_hz": Dataset(np.array([100.0, 20.0]), "Hz", ("r",)),
            "gain": Dataset(g, "1", ("m", "r")),
        }


def test_lookup_interpolates_log_gain_and_refuses_off_table():
    p = _P()
    assert lookup_gain(p, 17.0, 100.0) == pytest.approx(math.sqrt(2e-3 * 1e-3))
    assert lookup_gain(p, 12.0, 20.0) == pytest.approx(1e-3)  # brighter: first node
    with pytest.raises(AxisOutOfRange, match="fainter"):
        lookup_gain(p, 20.5, 100.0)
    with pytest.raises(AxisOutOfRange, match="not a node"):
        lookup_gain(p, 17.0, 50.0)
