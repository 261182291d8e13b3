"""The gate's paired reference: the runner's own zonal interaction and reconstructor."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.control.adapters import from_controller
from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.reference import (
    config_controller,
    measured_interaction,
    reference_reconstructor,
)


@pytest.fixture(scope="module")
def pm(mini_cfg):
    return PhysicalModel(mini_cfg, options=RunnerOptions(duration_s=0.02, subharmonic_levels=0))


def test_measured_interaction_is_the_models_own(pm):
    d = measured_interaction(pm)
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )
    np.testing.assert_allclose(d, pm.dm_to_slopes[rows], rtol=1e-9, atol=1e-12)


def test_reference_is_blind_to_the_lgs_tip_tilt_focus_and_inverts_the_rest(pm):
    d = measured_interaction(pm)
    m = reference_reconstructor(pm, d, 1e-6)
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )
    for n in lgs:
        sig = runner_ttf_signatures(pm, n)[rows]
        assert np.linalg.norm(m @ sig) < 1e-8 * np.linalg.norm(m) * np.linalg.norm(sig)
    # a DM shape the LGS see well (a mid-order M4 pattern, no TT/focus) comes back
    x = np.zeros(d.shape[1])
    n_m4 = pm.command_slices["M4"].stop
    x[:n_m4] = np.sin(np.arange(n_m4) * 0.9)
    df = d.copy()
    m2 = reference_reconstructor(pm, df, 1e-6, overwrite=True)
    np.testing.assert_allclose(m2, m)
    y = m @ (df @ x)
    assert np.linalg.norm(df @ (y - x)) < 1e-3 * np.linalg.norm(df @ x)


def test_config_controller_is_the_configured_one(mini_cfg):
    spec = config_controller(mini_cfg)
    tf = from_controller(mini_cfg.loops.ho.controller)
    np.testing.assert_allclose(spec.num, tf.num)
    np.testing.assert_allclose(spec.den, tf.den)
    assert spec.delay_frames == mini_cfg.loops.ho.delay_frames
    assert spec.rate_hz == mini_cfg.loops.ho.rate_hz
    n = mini_cfg.loops.ho.closure_ramp_frames
    assert spec.gain_ramp[0] == 0.0 and spec.gain_ramp[-1] == 1.0 and spec.gain_ramp.size == n + 1
