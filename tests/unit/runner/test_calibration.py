"""Push-pull calibration on the runner: exact without noise, the stated noise with it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.runner.calibration import push_pull
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


@pytest.fixture(scope="module")
def model(mini_cfg):
    return PhysicalModel(mini_cfg, seed=3, options=RunnerOptions(duration_s=0.0))


def _shapes(model, dm, n=5, seed=0):
    k = model.command_slices[dm].stop - model.command_slices[dm].start
    return np.random.default_rng(seed).standard_normal((k, n)) * 1e-2


def test_noise_free_push_pull_is_the_model_response(model):
    shapes = _shapes(model, "M4")
    d, rms = push_pull(model, "LGSWFS2", "M4", shapes, noise=False)
    want = model.dm_to_slopes[model.slope_slices["LGSWFS2"]][:, model.command_slices["M4"]]
    np.testing.assert_allclose(d, want @ shapes, rtol=1e-9, atol=1e-12 * np.abs(d).max())
    assert rms == 0.0


def test_static_sodium_bias_cancels_in_the_difference(mini_cfg):
    m = PhysicalModel(mini_cfg, seed=3, options=RunnerOptions(duration_s=0.0, noise=False))
    shapes = _shapes(m, "DM2")
    ref, _ = push_pull(m, "LGSWFS4", "DM2", shapes)
    m.set_sodium_altitude_error(400.0)
    biased, _ = push_pull(m, "LGSWFS4", "DM2", shapes)
    np.testing.assert_allclose(biased, ref, atol=1e-9 * np.abs(ref).max())


def test_noise_figure_matches_the_spread_of_repeated_measurements(model):
    shapes = _shapes(model, "M4", n=40, seed=1)
    a, rms = push_pull(model, "LGSWFS1", "M4", shapes, amplitude_m=20e-9, repeats=2)
    b, rms_b = push_pull(model, "LGSWFS1", "M4", shapes, amplitude_m=20e-9, repeats=2)
    spread = np.std(a - b) / math.sqrt(2.0)  # per-element RMS of one measurement
    assert rms > 0 and rms_b > 0
    assert spread == pytest.approx(rms, rel=0.15)  # 16 noise frames estimate σ to ~10 %


def test_bad_arguments_are_refused(model):
    shapes = _shapes(model, "M4")
    with pytest.raises(ValueError, match="amplitude"):
        push_pull(model, "LGSWFS1", "M4", shapes, amplitude_m=0.0)
    with pytest.raises(ValueError, match="actuators"):
        push_pull(model, "LGSWFS1", "M4", shapes[:-1])
