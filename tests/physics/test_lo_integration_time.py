"""LO integration time from the predicted residual variance (issue 31).

Checks: the latency rule against the seed's frame counts, the allowed set against the HO
cycle, and the physics of the choice — a noisier measurement (fainter star) never gets a
shorter integration, a bright star the shortest one, the 2×2 LO WFS at H 20 a longer
one than at H 14 (seed Table 2's trend).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.control.lo_integration import (
    allowed_integration_times,
    latency_delay_frames,
    optimal_integration_time,
)
from morfeo_calib.control.transfer import iir
from morfeo_calib.runner.windshake import WindshakeModel
from morfeo_calib.sensors.noise import wfs_slope_noise
from morfeo_calib.units import ARCSEC

MAS = 1e-3 * ARCSEC
IIR = iir(1.0, (0.85, 0.45), (1.0, 0.995))


def test_latency_and_allowed_times_follow_the_seed():
    assert latency_delay_frames(1e-3) == pytest.approx(3.0)  # "3 frames at 1 kHz"
    assert latency_delay_frames(2e-3) == pytest.approx(2.0)  # "about 2 at 500 Hz"
    ms = [round(t * 1e3, 9) for t in allowed_integration_times()]
    assert ms == [1.0, 2.0, 4.0, 6.0, 8.0, 10.0]


def test_a_noisier_measurement_never_gets_a_shorter_integration():
    ws = WindshakeModel((150 * MAS, 150 * MAS))
    chosen = []
    for sigma_1ms in (0.05, 2.0, 10.0):  # photon-limited: σ² ∝ 1/T
        out = optimal_integration_time(
            lambda f: ws(f)[:, 0], lambda t, s=sigma_1ms: (s * MAS) ** 2 * 1e-3 / t, IIR
        )
        v = [c.predicted_variance for _, c in out.candidates]
        assert out.choice.predicted_variance == min(v)
        assert all(c.sensitivity_peak < 2.0 for _, c in out.candidates)
        chosen.append(out.t_int_s)
    assert chosen == sorted(chosen) and chosen[0] == pytest.approx(1e-3)
    assert chosen[-1] > 2e-3


def _lowfs_variance(cfg, name, mag):
    w0 = next(w for w in cfg.wfs if w.name == name)
    stars = tuple(
        s.model_copy(update={"magnitudes": {**s.magnitudes, "H": mag}})
        if s.name == w0.source
        else s
        for s in cfg.ngs
    )
    c = cfg.model_copy(update={"ngs": stars})

    def var(t):
        sn = wfs_slope_noise(c, w0.model_copy(update={"frame_rate_hz": 1.0 / t}))
        return float(1.0 / np.sum(1.0 / sn.xx))  # tilt from the lenslets, inverse-variance

    return var


def test_the_2x2_lo_wfs_integrates_longer_on_a_faint_star(morfeo_cfg):
    ws = WindshakeModel.seed(morfeo_cfg.telescope.diameter_m)
    t = {}
    for mag in (14.0, 20.0):
        out = optimal_integration_time(
            lambda f: ws(f)[:, 0], _lowfs_variance(morfeo_cfg, "LOWFS3", mag), IIR
        )
        t[mag] = out.t_int_s
        assert math.isfinite(out.choice.predicted_variance)
    assert t[14.0] == pytest.approx(1e-3)
    assert t[20.0] >= 4e-3  # measured: 4 ms (seed Table 2, 2×2: 8 ms)
