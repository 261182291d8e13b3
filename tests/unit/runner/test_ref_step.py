"""The Ref step check's model: the expected trajectory and the gain fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.runner.ref_step import (
    GAIN_PER_CYCLE,
    expected_remaining,
    fitted_gain_ratio,
)


def _with_ref_delay(cfg, delay: float):
    ref = cfg.loops.ref.model_copy(update={"delay_frames": delay})
    return cfg.model_copy(update={"loops": cfg.loops.model_copy(update={"ref": ref})})


def test_one_frame_delay_integrator_leaves_geometric_decay(mini_cfg):
    """``x ← x + g (1 − x)`` applied the next cycle: ``q_k = (1 − g)^k``."""
    cfg = _with_ref_delay(mini_cfg, 1.0)
    q = expected_remaining(cfg, 40)
    np.testing.assert_allclose(q, (1 - GAIN_PER_CYCLE) ** np.arange(1, 41), rtol=1e-12)


def test_longer_delay_only_lags_the_decay(mini_cfg):
    q1 = expected_remaining(_with_ref_delay(mini_cfg, 1.0), 60)
    q3 = expected_remaining(_with_ref_delay(mini_cfg, 3.0), 60)
    assert np.all(q3[:2] == 1.0) and q3[2] == pytest.approx(q1[0])
    assert q3[-1] == pytest.approx(q1[-1], rel=0.1)


@pytest.mark.parametrize("ratio, lag", [(1.0, 0), (0.7, 2), (1.6, 3)])
def test_fit_recovers_gain_and_ignores_lag(mini_cfg, ratio, lag):
    q = expected_remaining(mini_cfg, 67, GAIN_PER_CYCLE * ratio, lag)
    got, rms = fitted_gain_ratio(mini_cfg, q, 10)
    assert abs(math.log2(got / ratio)) <= 1 / 16 + 1e-9
    assert rms < 0.01


def test_growing_trajectory_fits_no_integrator(mini_cfg):
    q = 1.02 ** np.arange(1, 68)  # a Ref loop of the wrong sign
    _, rms = fitted_gain_ratio(mini_cfg, q, 10)
    assert rms > 0.5
