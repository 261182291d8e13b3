"""The temporal_filters product stores each controller exactly once (gain included once)."""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from morfeo_calib.control.stage import compute
from morfeo_calib.pipeline.stage import StageContext


def test_stored_filters_reproduce_the_configured_controllers(mini_cfg):
    res = compute(StageContext(mini_cfg, {}, {}, lambda f, xs: [f(x) for x in xs]))
    d = res.datasets
    e = np.zeros(50)
    e[0] = 1.0
    # HO integrator, gain 0.25: impulse response is a step of height 0.25.
    ho = lfilter(d["ho/num"].data, d["ho/den"].data, e)
    np.testing.assert_allclose(ho, 0.25)
    # LO tip-tilt IIR g (z−0.85)(z−0.45)/((z−1)(z−0.995)): first sample is g = 0.4.
    tt = lfilter(d["lo_tip_tilt/num"].data, d["lo_tip_tilt/den"].data, e)
    assert tt[0] == 0.4
    assert res.metadata["analysis"]["ho"]["max_stable_gain"] > 0.25
