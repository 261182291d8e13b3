"""Transfer-function conventions and constructors (control/transfer.py)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config.models import IIRFilter, Integrator
from morfeo_calib.control.adapters import from_controller
from morfeo_calib.control.transfer import (
    TransferFunction,
    delay,
    iir,
    integrator,
)

Z = np.exp(1j * np.linspace(0.01, np.pi, 57))


def test_integrator_is_the_leaky_difference_equation():
    c = integrator(0.3, leak=0.9)
    np.testing.assert_allclose(c.num, [0.3])
    np.testing.assert_allclose(c.den, [1.0, -0.9])
    np.testing.assert_allclose(c(Z), 0.3 / (1 - 0.9 / Z), rtol=1e-14)
    assert c.gain == 0.3
    np.testing.assert_allclose(c.poles(), [0.9])
    assert c.dc_gain() == pytest.approx(3.0)
    assert integrator(0.3).dc_gain() == np.inf


def test_iir_matches_the_seed_pole_zero_form():
    g, zs, ps = 0.4, (0.85, 0.45), (1.0, 0.995)
    h = iir(g, zs, ps)
    want = g * (Z - zs[0]) * (Z - zs[1]) / ((Z - ps[0]) * (Z - ps[1]))
    np.testing.assert_allclose(h(Z), want, rtol=1e-12)
    np.testing.assert_allclose(np.sort(h.zeros().real), sorted(zs), atol=1e-12)
    np.testing.assert_allclose(np.sort(h.poles().real), sorted(ps), atol=1e-12)
    assert h.gain == g


def test_iir_with_fewer_zeros_than_poles_carries_the_excess_as_delay():
    h = iir(0.5, (0.2,), (0.9, 0.1))
    want = 0.5 * (Z - 0.2) / ((Z - 0.9) * (Z - 0.1))
    np.testing.assert_allclose(h(Z), want, rtol=1e-12)
    assert h.num[0] == 0.0
    with pytest.raises(ValueError, match="causal"):
        iir(0.5, (0.1, 0.2), (0.9,))


def test_integer_and_fractional_delays():
    np.testing.assert_allclose(delay(3)(Z), Z**-3, rtol=1e-13)
    np.testing.assert_allclose(delay(0)(Z), np.ones_like(Z))
    # d = n + f: (1 − f) z⁻ⁿ + f z⁻ⁿ⁻¹ (linear interpolation between the two frames).
    np.testing.assert_allclose(delay(2.25)(Z), 0.75 * Z**-2 + 0.25 * Z**-3, rtol=1e-13)
    np.testing.assert_allclose(delay(2.0 + 1e-12).num, delay(2).num)
    with pytest.raises(ValueError):
        delay(-1)


def test_from_config_controllers():
    a = from_controller(Integrator(gain=0.25, leak=0.99))
    np.testing.assert_allclose(a(Z), integrator(0.25, 0.99)(Z))
    b = from_controller(IIRFilter(gain=0.4))
    np.testing.assert_allclose(b(Z), iir(0.4, (0.85, 0.45), (1.0, 0.995))(Z))


def test_normalisation_series_and_scaling():
    h = TransferFunction(np.array([2.0, 1.0]), np.array([2.0, -1.0]))
    np.testing.assert_allclose(h.den, [1.0, -0.5])
    np.testing.assert_allclose(h.num, [1.0, 0.5])
    s = integrator(0.2) * delay(2)
    np.testing.assert_allclose(s(Z), 0.2 / (1 - 1 / Z) * Z**-2, rtol=1e-13)
    k = integrator(0.2).scaled(3.0)
    assert k.gain == pytest.approx(0.6)
    np.testing.assert_allclose(k(Z), 0.6 / (1 - 1 / Z), rtol=1e-13)
    np.testing.assert_allclose(
        integrator(0.5).frequency_response(np.array([125.0]), 500.0), 0.5 / (1 - 1 / 1j)
    )
    assert "TransferFunction" in repr(k)


@pytest.mark.parametrize(
    ("num", "den"),
    [([1.0], [0.0, 1.0]), ([np.nan], [1.0]), ([], [1.0]), ([[1.0]], [1.0])],
)
def test_invalid_polynomials_are_refused(num, den):
    with pytest.raises(ValueError):
        TransferFunction(np.array(num), np.array(den))


def test_invalid_gains_are_refused():
    with pytest.raises(ValueError):
        integrator(0.0)
    with pytest.raises(ValueError):
        integrator(0.5, leak=1.5)
    with pytest.raises(ValueError):
        iir(-1.0, (), ())
