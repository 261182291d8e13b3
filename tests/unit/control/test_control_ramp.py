"""Closure ramps: the ramped transient never exceeds the abrupt one, for every loop as
the runner closes it (HO integrator, LO tip-tilt IIR alone and inside the complementary
filter, LO focus, Ref); peaks checked by a plain loop written here."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.control import ramp as rp
from morfeo_calib.control.transfer import complementary_equivalent, iir, integrator

TT = iir(0.4, (0.85, 0.45), (1.0, 0.995))
LOOPS = {
    "ho": (integrator(0.25), 3.0),
    "lo_tip_tilt": (TT, 2.0),
    "lo_tip_tilt_multirate": (complementary_equivalent(TT, 0.02), 2.0),
    "lo_focus": (integrator(0.3), 2.0),
    "ref": (integrator(6e-4), 2.0),
    "ho_fractional": (integrator(0.3), 2.5),
}


def _plain_peak(controller, d: int, ramp, n=4000):
    """Peak correction for a unit step, integer delay, direct-form difference equation."""
    b, a = np.asarray(controller.num), np.asarray(controller.den)
    e_hist, c_hist = np.zeros(b.size), np.zeros(max(a.size - 1, 1))
    cmd = np.zeros(n)
    peak = 0.0
    for k in range(n):
        corr = cmd[k - d] if k >= d else 0.0
        peak = max(peak, corr)
        g = ramp[min(k, len(ramp) - 1)]
        e_hist = np.roll(e_hist, 1)
        e_hist[0] = g * (1.0 - corr)
        c = b @ e_hist - a[1:] @ c_hist[: a.size - 1]
        c_hist = np.roll(c_hist, 1)
        c_hist[0] = c
        cmd[k] = c
    return peak


def test_the_default_linear_ramp_worsens_the_tip_tilt_transient():
    # the defect: 1.30 abrupt, 1.33 with 100 linear frames (1.37 → 1.46 multirate)
    linear = rp.ramp_shape("linear", 100)
    controller, d = LOOPS["lo_tip_tilt"]
    assert _plain_peak(controller, 2, [1.0]) == pytest.approx(1.3004, abs=1e-3)
    assert _plain_peak(controller, 2, linear) == pytest.approx(1.3327, abs=1e-3)
    assert rp.step_peak(controller, d, linear) == pytest.approx(_plain_peak(controller, 2, linear),
                                                                 rel=1e-9)  # fmt: skip


@pytest.mark.parametrize("loop", sorted(LOOPS))
@pytest.mark.parametrize("frames", [0, 30, 100, 300])
def test_designed_ramp_peak_is_not_above_the_abrupt_peak(loop, frames):
    controller, d = LOOPS[loop]
    design = rp.design_ramp(controller, d, frames)
    assert design.n_frames <= frames
    assert design.ramp[0] >= 0.0 and design.ramp[-1] == pytest.approx(1.0)
    assert np.all(np.diff(design.ramp) >= -1e-15)
    assert design.ramped_peak <= design.abrupt_peak * (1 + 1e-9)
    if float(d).is_integer() and loop != "ref":  # the plain loop of this file: integer d
        plain = _plain_peak(controller, int(d), design.ramp)
        assert plain <= _plain_peak(controller, int(d), [1.0]) * (1 + 1e-9)


def test_the_ramp_is_kept_as_long_as_asked_where_it_does_no_harm():
    for loop in ("ho", "lo_focus", "lo_tip_tilt"):
        controller, d = LOOPS[loop]
        assert rp.design_ramp(controller, d, 100).n_frames == 100, loop
    # inside the complementary filter a 100-frame ramp would overshoot: it is shortened
    controller, d = LOOPS["lo_tip_tilt_multirate"]
    design = rp.design_ramp(controller, d, 100)
    assert 0 < design.n_frames < 100


def test_an_unstable_loop_has_an_infinite_peak():
    assert rp.step_peak(integrator(1.5), 3.0, np.ones(1)) == float("inf")


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="unknown ramp shape"):
        rp.ramp_shape("cubic", 10)
    with pytest.raises(ValueError, match="≥ 0"):
        rp.ramp_shape("linear", -1)
