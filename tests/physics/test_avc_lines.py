"""AVC against lines in time-domain loops written here (a scalar loop with the plant's
delay): detection in turbulence + noise, rejection of a drifting line by the tracking
instance, and the held instance's rejection equal to the resonator's analysis."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as ss

from morfeo_calib.control import avc
from morfeo_calib.control.transfer import iir, integrator

FS = 500.0
N = int(60 * FS)  # 60 s of telemetry


def _continuum(rng):
    """Low-frequency turbulence-like AR(1) plus white measurement noise."""
    return 0.05 * ss.lfilter(
        [1.0], [1.0, -0.98], rng.standard_normal(N)
    ) + 0.3 * rng.standard_normal(N)


def _welch(x):
    return ss.welch(x, fs=FS, window="hann", nperseg=1024, noverlap=512)


@pytest.mark.parametrize("seed", range(20))
def test_no_false_line_in_turbulence_and_noise(seed):
    x = _continuum(np.random.default_rng(seed))
    assert avc.detect_lines(x, FS) == []


@pytest.mark.parametrize("seed", range(5))
def test_every_line_three_times_the_continuum_is_found_within_a_tenth_of_a_hertz(seed):
    rng = np.random.default_rng(100 + seed)
    base = _continuum(rng)
    _, p_cont = _welch(_continuum(np.random.default_rng(10_000 + seed)))  # the continuum's level
    t = np.arange(N) / FS
    freqs = np.sort(rng.uniform(2.0, 200.0, 4))
    x = base.copy()
    for f0 in freqs:
        tone = np.sin(2 * math.pi * f0 * t + rng.uniform(0, 2 * math.pi))
        f, p_tone = _welch(tone)
        i = np.argmax(p_tone)
        k = int(np.argmin(np.abs(f - f0)))
        level = np.median(p_cont[max(k - 12, 0) : k + 13])
        x += math.sqrt(3.0 * level / p_tone[i]) * tone  # its Welch peak: 3× the continuum
    found = [ln.frequency_hz for ln in avc.detect_lines(x, FS)]
    for f0 in freqs:
        assert min(abs(np.array(found) - f0)) <= 0.1, (f0, found)
    assert len(found) <= len(freqs)  # nothing else


def _scalar_loop(controller, d, dist, bank=None):
    """Residual of the loop e = dist − z^−d·u, u = C·e (+ the AVC commands)."""
    b, a = np.asarray(controller.num), np.asarray(controller.den)
    e_hist, c_hist = np.zeros(b.size), np.zeros(max(a.size - 1, 1))
    cmd = np.zeros(dist.size)
    res = np.zeros(dist.size)
    for k in range(dist.size):
        e = dist[k] - (cmd[k - d] if k >= d else 0.0)
        res[k] = e
        e_hist = np.roll(e_hist, 1)
        e_hist[0] = e
        c = b @ e_hist - a[1:] @ c_hist[: a.size - 1]
        c_hist = np.roll(c_hist, 1)
        c_hist[0] = c
        cmd[k] = c + (bank.step(np.array([e]))[0] if bank is not None else 0.0)
    return res


@pytest.mark.parametrize("loop", [(integrator(0.25), 3), (iir(0.4, (0.85, 0.45), (1.0, 0.995)), 2)],
                         ids=["HO", "LO"])  # fmt: skip
def test_a_line_drifting_1_hz_in_60_s_is_tracked_with_15_db_rejection(loop):
    controller, d = loop
    t = np.arange(N) / FS
    f = 20.0 + t / 60.0
    dist = np.sin(2 * math.pi * np.cumsum(f) / FS)
    inst = avc.design_instance("tip", 20.0, controller, d, FS, amplitude=1.0)
    without = _scalar_loop(controller, d, dist)
    tracked = avc.AVCBank([inst], ["tip"])
    with_avc = _scalar_loop(controller, d, dist, tracked)
    held = _scalar_loop(controller, d, dist, avc.AVCBank([inst], ["tip"], track=False))
    after = slice(int(2 * FS), None)  # past the lock-in

    def db(r):
        return 10 * math.log10(np.mean(r[after] ** 2) / np.mean(without[after] ** 2))

    assert db(with_avc) <= -15.0
    assert db(held) > -15.0  # a held notch loses the line: tracking is what rejects it
    assert tracked.frequencies_hz[0] == pytest.approx(21.0, abs=0.05)


def test_the_held_instance_rejects_its_line_as_the_analysis_says():
    controller, d = integrator(0.25), 3
    inst = avc.design_instance("m", 31.0, controller, d, FS)
    t = np.arange(20_000) / FS
    for offset in (0.3, 0.6, 1.0):
        dist = np.sin(2 * math.pi * (31.0 + offset) * t)
        r0 = _scalar_loop(controller, d, dist)
        r1 = _scalar_loop(controller, d, dist, avc.AVCBank([inst], ["m"], track=False))
        tail = slice(10_000, None)
        measured = math.sqrt(np.mean(r1[tail] ** 2) / np.mean(r0[tail] ** 2))
        predicted = float(avc.rejection_ratio(inst, controller, d, [31.0 + offset])[0])
        assert measured == pytest.approx(predicted, rel=0.02), offset
