"""Spot monitoring on the runner's closed-loop Ref WFS frames (100 Hz): a cloud and a
1″ jump are detected and re-acquired; the window shrink loses no spot in 20 seeds; the
buffer lengthens for a fainter star."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.ngs.tracking import SpotTracker, TrackerSettings
from morfeo_calib.runner.ngs_frames import frame_model
from tests.conftest import MORFEO

RATE = 100.0
R_MAG = 16.8  # NGS1 of morfeo.yaml


@pytest.fixture(scope="module")
def model():
    return frame_model(load_config(MORFEO), "REFWFS1", seeing_arcsec=0.8, sky_mag_arcsec2=20.0,
                       integration_time_s=1.0 / RATE, grid_pixels=64)  # fmt: skip


def _run(model, seconds, position, flux_factor, seed, settings=None):
    """Push ``seconds`` of frames; ``position(t)`` [arcsec], ``flux_factor(t)``."""
    rng = np.random.default_rng(seed)
    fwhm_px, read = model.seeing_fwhm_px, model.coadded_read_noise_e
    tr = SpotTracker(RATE, fwhm_px, read, settings or TrackerSettings())
    for k in range(int(seconds * RATE)):
        t = k / RATE
        jitter = rng.normal(0.0, 0.02, 2)  # closed-loop residual tip-tilt per frame
        mag = R_MAG - 2.5 * math.log10(flux_factor(t))
        tr.push(model.coadded(np.asarray(position(t)) + jitter, mag, rng))
    return tr


def _first(events, state, after):
    return next((e for e in events if e.state == state and e.time_s > after), None)


@pytest.mark.slow
def test_a_cloud_is_detected_and_the_star_reacquired_after_it(model):
    pos = np.array([0.3, -0.2])
    tr = _run(model, 4.5, lambda t: pos, lambda t: 0.05 if 1.0 <= t < 3.0 else 1.0, seed=1)
    lost = _first(tr.events, "lost", 1.0)
    back = _first(tr.events, "reacquired", 3.0)
    assert lost is not None and lost.time_s < 1.5
    assert back is not None and back.time_s < 3.6
    assert not any(e.state in ("lost", "bad") for e in tr.events if e.time_s < 1.0)
    final = tr.events[-1]
    assert final.state in ("tracking", "reacquired")
    err = math.hypot(final.x * 0.165 - pos[0], final.y * 0.165 - pos[1])
    assert err < 0.1


@pytest.mark.slow
def test_a_one_arcsecond_jump_is_detected_and_reacquired(model):
    before, after = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    tr = _run(model, 2.5, lambda t: before if t < 1.0 else after, lambda t: 1.0, seed=2)
    lost = _first(tr.events, "lost", 1.0)
    back = _first(tr.events, "reacquired", 1.0)
    assert lost is not None and lost.time_s < 1.4
    assert back is not None and back.time_s < 1.8
    final = tr.events[-1]
    assert math.hypot(final.x * 0.165 - after[0], final.y * 0.165 - after[1]) < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20))
def test_the_window_shrink_does_not_lose_the_spot(model, seed):
    rng = np.random.default_rng(1000 + seed)
    pos = rng.uniform(-0.8, 0.8, 2)
    tr = _run(model, 0.8, lambda t: pos, lambda t: 1.0, seed=seed)
    assert tr.events and not any(e.state in ("lost", "bad", "reacquired") for e in tr.events)
    assert tr.window_px() == TrackerSettings().window_final_px
    assert min(e.window_px for e in tr.events) < TrackerSettings().window_initial_px


@pytest.mark.slow
def test_the_buffer_lengthens_for_a_fainter_star(model):
    def buffers(mag_offset):
        tr = _run(model, 1.0, lambda t: (0.0, 0.0), lambda t: 10 ** (-0.4 * mag_offset), seed=5)
        return np.median([e.buffer for e in tr.events[2:]])

    assert buffers(2.5) > buffers(0.0)
