"""AVC instances as resonators: their rejection, notch width and robustness computed from
the instance's own parameters by an independent resonator formula written here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.control import avc
from morfeo_calib.control.transfer import iir, integrator

HO = (integrator(0.25), 3, 500.0)  # mini's HO loop: integrator 0.25, 3 frames, 500 Hz
LO = (iir(0.4, (0.85, 0.45), (1.0, 0.995)), 2, 500.0)  # mini's LO tip-tilt filter


def _resonator(inst, z):
    """g·Σ_{n≥0} cos(Ωn + φ) z⁻ⁿ in closed form, from the instance's parameters alone."""
    w = 2 * math.pi * inst.frequency_hz / inst.rate_hz
    g, phi = inst.gain, inst.phase_rad
    return 0.5 * g * (np.exp(1j * phi) / (1 - np.exp(1j * w) / z)
                      + np.exp(-1j * phi) / (1 - np.exp(-1j * w) / z))  # fmt: skip


def _ratio(inst, controller, d, f_hz):
    """|S/S₀| with S₀ = 1/(1 + C z^−d), S = 1/(1 + (C + C_i) z^−d), integer d."""
    z = np.exp(2j * math.pi * np.asarray(f_hz, float) / inst.rate_hz)
    c = np.polyval(controller.num[::-1], 1 / z) / np.polyval(controller.den[::-1], 1 / z)
    p = z ** (-d)
    s0 = 1 / (1 + c * p)
    s = 1 / (1 + (c + _resonator(inst, z)) * p)
    return np.abs(s / s0)


def _char_roots(controller, insts, d):
    """Closed-loop poles: roots of den_tot + z^−d num_tot (in z), built here."""
    num, den = np.asarray(controller.num), np.asarray(controller.den)
    for i in insts:
        w = 2 * math.pi * i.frequency_hz / i.rate_hz
        rn = np.array([i.gain * math.cos(i.phase_rad), -i.gain * math.cos(i.phase_rad - w)])
        rd = np.array([1.0, -2 * math.cos(w), 1.0])
        num = np.polyadd(np.convolve(num, rd)[::-1], np.convolve(rn, den)[::-1])[::-1]
        den = np.convolve(den, rd)
    c = np.zeros(max(den.size, num.size + d))
    c[: den.size] += den
    c[d : d + num.size] += num
    return np.roots(c)


@pytest.mark.parametrize("loop", [HO, LO], ids=["HO", "LO"])
@pytest.mark.parametrize("f_line", [3.0, 12.5, 37.0, 111.0])
def test_single_instance_rejects_20_db_within_5_centihertz(loop, f_line):
    controller, d, fs = loop
    inst = avc.design_instance("m", f_line, controller, d, fs)
    r = _ratio(inst, controller, d, [f_line - 0.05, f_line + 0.05])
    assert np.all(20 * np.log10(r) <= -20.0), 20 * np.log10(r)
    # the package's own figure is the same number
    assert np.allclose(avc.rejection_ratio(inst, controller, d, [f_line - 0.05]), r[0], rtol=1e-9)


@pytest.mark.parametrize("loop", [HO, LO], ids=["HO", "LO"])
@pytest.mark.parametrize(("f_line", "width"), [(12.5, 1.2), (37.0, 0.6), (80.0, 2.5)])
def test_notch_width_is_the_design_width_within_15_percent(loop, f_line, width):
    controller, d, fs = loop
    inst = avc.design_instance("m", f_line, controller, d, fs, width_hz=width)
    f = np.linspace(f_line - 3 * width, f_line + 3 * width, 60001)
    below = f[_ratio(inst, controller, d, f) < 1 / math.sqrt(2)]
    measured = below.max() - below.min()
    assert measured == pytest.approx(width, rel=0.15)
    assert inst.notch_width_hz == pytest.approx(width, rel=1e-12)


@pytest.mark.parametrize("loop", [HO, LO], ids=["HO", "LO"])
@pytest.mark.parametrize("error_deg", [-60.0, -30.0, 30.0, 60.0])
def test_stable_for_plant_phase_errors_up_to_60_degrees(loop, error_deg):
    controller, d, fs = loop
    for f_line in (5.0, 37.0, 120.0):
        inst = avc.design_instance("m", f_line, controller, d, fs,
                                   phase_error_rad=math.radians(error_deg))  # fmt: skip
        roots = _char_roots(controller, [inst], d)
        assert np.max(np.abs(roots)) < 1.0, (f_line, error_deg)
        # still a notch at the line (infinite gain there: full rejection)
        assert _ratio(inst, controller, d, [f_line + 1e-7])[0] < 1e-3


def test_a_phase_error_beyond_90_degrees_is_unstable():
    controller, d, fs = HO
    inst = avc.design_instance("m", 37.0, controller, d, fs, phase_error_rad=math.radians(120))
    assert np.max(np.abs(_char_roots(controller, [inst], d))) > 1.0
    assert not avc.avc_loop_check("m", controller, d, [inst], 2.0).stable


def test_six_lines_at_an_aggressive_gain_are_refused_a_lower_gain_accepted():
    controller, d, fs = HO
    lines = [7.0, 11.0, 19.0, 27.0, 41.0, 55.0]
    # mini's HO loop already sits at ‖S‖∞ 1.84: each instance's skirt adds phase lag at
    # the loop's crossover (≈ 37 Hz), so six lines need notches 5× narrower than the
    # default (0.24 Hz), and 4× wider ones destabilise it
    default = [avc.design_instance("ho_mode_3", f, controller, d, fs) for f in lines]
    nominal = avc.scaled_gains(default, 0.2)
    aggressive = avc.scaled_gains(default, 4.0)
    bad = avc.avc_loop_check("ho_mode_3", controller, d, aggressive, 2.0)
    assert not bad.passed and bad.offending
    assert all(name.startswith("ho_mode_3@") for name in bad.offending)
    # the loop analysis' verdict agrees with the independent poles / dense-grid peak
    f = np.linspace(0.01, fs / 2, 200001)
    z = np.exp(2j * math.pi * f / fs)
    c = np.polyval(controller.num[::-1], 1 / z) / np.polyval(controller.den[::-1], 1 / z)
    c = c + sum(_resonator(i, z) for i in aggressive)
    dense = np.max(np.abs(1 / (1 + c * z ** (-d))))
    unstable = np.max(np.abs(_char_roots(controller, aggressive, d))) >= 1.0
    assert unstable or dense >= 2.0
    good = avc.avc_loop_check("ho_mode_3", controller, d, nominal, 2.0)
    assert good.passed and good.offending == ()
    assert np.max(np.abs(_char_roots(controller, nominal, d))) < 1.0
    assert good.sensitivity_peak == pytest.approx(
        np.max(np.abs(1 / (1 + (c - sum(_resonator(i, z) for i in aggressive)
                                + sum(_resonator(i, z) for i in nominal)) * z ** (-d)))),
        rel=2e-3,
    )  # fmt: skip


def test_the_time_domain_instance_is_the_resonator():
    controller, d, fs = LO
    insts = [avc.design_instance("tip", 13.0, controller, d, fs),
             avc.design_instance("tilt", 29.0, controller, d, fs)]  # fmt: skip
    bank = avc.AVCBank(insts, ["tip", "tilt"], track=False)
    n = 200
    out = np.array([bank.step(np.array([1.0, 2.0]) if k == 0 else np.zeros(2)) for k in range(n)])
    for m, (inst, amp) in enumerate(zip(insts, (1.0, 2.0), strict=True)):
        k = np.arange(n)
        expect = amp * inst.gain * np.cos(inst.omega * k + inst.phase_rad)
        assert np.allclose(out[:, m], expect, rtol=1e-10, atol=1e-14)


def test_bad_designs_are_refused():
    controller, d, fs = HO
    for f in (0.0, -1.0, 250.0, 300.0):
        with pytest.raises(ValueError, match="Nyquist"):
            avc.design_instance("m", f, controller, d, fs)
    with pytest.raises(ValueError, match="width"):
        avc.design_instance("m", 10.0, controller, d, fs, width_hz=0.0)
    with pytest.raises(ValueError, match="unknown modes"):
        avc.AVCBank([avc.design_instance("x", 10.0, controller, d, fs)], ["tip"])
