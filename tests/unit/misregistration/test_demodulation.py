"""Lock-in demodulation of sinusoidal probes in closed-loop telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.misregistration.demodulation import demodulate
from morfeo_calib.misregistration.measurement import BadMeasurement

FS = 500.0
N = 4000  # 8 s: bins of 0.125 Hz
FREQS = np.array([11.0, 17.3, 23.9, 31.1, 41.7])
AMP = 20e-9  # probe amplitude [m RMS of mode]
GAIN = 0.8  # |h|: the loop's in-band attenuation of the probe
DELAY = 2.5  # frames (5 ms): phase 2π f τ ≤ 75° at 41.7 Hz
SIGMA = 2e-7  # slope noise [rad]


def _record(rng, n=N, freqs=FREQS, sigma=SIGMA, walk=5e-8, n_slopes=60):
    t = np.arange(n) / FS
    d = rng.normal(0, 1.0, (n_slopes, freqs.size))  # rad per m RMS of mode
    phase0 = rng.uniform(0, 2 * np.pi, freqs.size)
    cmd = AMP * np.sin(2 * np.pi * np.outer(t, freqs) + phase0)
    # what reaches the DM: gain and delay of the loop (a known complex transfer)
    dm = GAIN * AMP * np.sin(2 * np.pi * np.outer(t - DELAY / FS, freqs) + phase0)
    slopes = dm @ d.T + rng.normal(0, sigma, (n, n_slopes))
    slopes += np.cumsum(rng.normal(0, walk, (n, n_slopes)), axis=0)  # random-walk residual
    return slopes, cmd, d


def test_recovers_interaction_up_to_positive_column_scale():
    rng = np.random.default_rng(0)
    slopes, cmd, d = _record(rng)
    m, noise = demodulate(slopes, cmd, FS, FREQS)
    assert m.shape == d.shape
    # the random walk adds to the white noise at the probe frequencies: the out-of-band
    # estimate sees both, and the actual error matches it
    assert noise > _theory(SIGMA)
    err = m - GAIN * d
    assert np.sqrt(np.mean(err**2)) == pytest.approx(noise, rel=0.3)
    assert np.max(np.abs(err)) < 5.0 * noise
    # the loop's phase is removed (in-phase projection), the gain stays (positive scale)
    scale = np.sum(m * d, axis=0) / np.sum(d * d, axis=0)
    assert np.all(np.abs(scale - GAIN) < 5 * noise / np.sqrt(np.sum(d * d, axis=0)))


def test_sign_follows_reference_when_given():
    rng = np.random.default_rng(1)
    slopes, cmd, d = _record(rng)
    m, _ = demodulate(slopes, cmd, FS, FREQS)
    flip = np.array([1, -1, 1, -1, 1.0])
    m2, _ = demodulate(slopes, cmd, FS, FREQS, reference=d * flip)
    np.testing.assert_allclose(m2, m * flip)


def _theory(sigma):
    """Per-element noise of a Hann lock-in in white noise: σ·sqrt(Σw²/2) / |Σ w A/2|."""
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(N) / N)
    return sigma * math.sqrt(np.sum(w**2) / 2) / (AMP / 2 * np.sum(w))


def test_noise_estimate_matches_white_noise_theory():
    rng = np.random.default_rng(2)
    for sigma in (1e-6, 1e-7):
        slopes, cmd, d = _record(rng, sigma=sigma, walk=0.0)
        m, noise = demodulate(slopes, cmd, FS, FREQS)
        assert noise == pytest.approx(_theory(sigma), rel=0.05)
        assert np.sqrt(np.mean((m - GAIN * d) ** 2)) == pytest.approx(noise, rel=0.2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": 400}, "too short"),  # 0.8 s: 1.25 Hz bins, 6.6 Hz apart needs 7.5 Hz
        ({"freqs": np.array([11.0, 11.5, 23.9])}, "closer than"),
        ({"freqs": np.array([11.0, 22.0, 31.1])}, "harmonic 2"),
        ({"freqs": np.array([11.0, 250.0])}, "Nyquist"),
        ({"freqs": np.array([11.0, 300.0])}, "Nyquist"),
        ({"freqs": np.array([0.2, 17.3])}, "DC"),
    ],
)
def test_refuses_unresolvable_probes(kwargs, match):
    rng = np.random.default_rng(3)
    freqs = kwargs.get("freqs", FREQS)
    n = kwargs.get("n", N)
    t = np.arange(n) / FS
    cmd = AMP * np.sin(2 * np.pi * np.outer(t, freqs))
    slopes = rng.normal(0, SIGMA, (n, 8))
    with pytest.raises(BadMeasurement, match=match):
        demodulate(slopes, cmd, FS, freqs)


def test_refuses_bad_data():
    rng = np.random.default_rng(4)
    slopes, cmd, _ = _record(rng, n_slopes=8)
    with pytest.raises(BadMeasurement, match="mismatched"):
        demodulate(slopes[:-1], cmd, FS, FREQS)
    with pytest.raises(BadMeasurement, match="probe frequencies for"):
        demodulate(slopes, cmd, FS, FREQS[:-1])
    with pytest.raises(BadMeasurement, match="2-D"):
        demodulate(slopes[:, 0], cmd, FS, FREQS)
    bad = slopes.copy()
    bad[10, 3] = np.nan
    with pytest.raises(BadMeasurement, match="slopes: 1 non-finite values"):
        demodulate(bad, cmd, FS, FREQS)
    bad = cmd.copy()
    bad[5, 1] = np.inf
    with pytest.raises(BadMeasurement, match="commands: 1 non-finite"):
        demodulate(slopes, bad, FS, FREQS)
    silent = cmd.copy()
    silent[:, 2] = 0.0
    with pytest.raises(BadMeasurement, match=r"column\(s\) \[2\] carry no signal"):
        demodulate(slopes, silent, FS, FREQS)
    with pytest.raises(BadMeasurement, match="reference shape"):
        demodulate(slopes, cmd, FS, FREQS, reference=np.zeros((3, 3)))
    with pytest.raises(BadMeasurement, match="real numbers"):
        demodulate(slopes.astype(complex), cmd, FS, FREQS)


def test_chosen_probe_frequencies_pass_the_check_or_say_why():
    from morfeo_calib.misregistration.demodulation import (
        check_probe_frequencies,
        choose_probe_frequencies,
    )

    f = choose_probe_frequencies(20, 2000, 500.0, 170.0, 245.0)
    assert f.size == 20 and np.all((f >= 170.0) & (f < 245.0))
    check_probe_frequencies(2000, 500.0, f)  # does not raise
    with pytest.raises(BadMeasurement, match="only .* of 20 probe frequencies"):
        choose_probe_frequencies(20, 500, 500.0, 170.0, 200.0)


def test_per_probe_noise_is_the_columns_noise():
    """Noise of one slope record, per probe: its RMS is the scalar noise."""
    rng = np.random.default_rng(6)
    slopes, cmd, _ = _record(rng, sigma=1e-6, walk=0.0)
    _, scalar = demodulate(slopes, cmd, FS, FREQS)
    _, per = demodulate(slopes, cmd, FS, FREQS, per_probe=True)
    assert per.shape == (len(FREQS),)
    assert float(np.sqrt(np.mean(per**2))) == pytest.approx(scalar, rel=1e-12)
    np.testing.assert_allclose(per, _theory(1e-6), rtol=0.1)
