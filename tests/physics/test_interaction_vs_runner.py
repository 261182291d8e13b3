"""Two independent models of the same sensor agree: the closed-form interaction matrix
(edge integrals of the Gaussian influence functions) and the runner's physical model
(DM surface sampled on a fine grid, slopes from finite differences of the phase).

The runner's finite differences carry a first-order sampling error, so the check is a
convergence one: doubling the runner's sampling halves the difference, and at 4× the
configured pupil sampling the two agree to a few per cent on every (WFS, DM) pair. This
also pins the conventions the closed loop relies on: slope frame (lenslet axes), slope
ordering, sign, and the units of commands and slopes.
"""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


@pytest.fixture(scope="module")
def runners(mini_cfg):
    return {
        ov: PhysicalModel(
            mini_cfg, seed=1, options=RunnerOptions(noise=False, duration_s=0.01, oversampling=ov)
        )
        for ov in (2, 4)
    }


def _runner_block(cfg, runner, wfs, dm, m2c):
    planes = plane_models(cfg)
    n_cmd = sum(len(planes[d.name].positions) for d in cfg.dms)
    zero_layers = [np.zeros_like(w) for w in runner.layer_opd(0.0)]
    out = np.empty((runner.slope_slices[wfs].stop - runner.slope_slices[wfs].start, m2c.shape[1]))
    for k in range(m2c.shape[1]):
        c = np.zeros(n_cmd)
        c[runner.command_slices[dm]] = m2c[:, k]
        out[:, k] = runner.geometric_slopes(0.0, c, zero_layers)[runner.slope_slices[wfs]]
    return out


@pytest.mark.parametrize("wfs", ["LGSWFS1", "LGSWFS5", "REFWFS2", "LOWFS3"])
@pytest.mark.parametrize("dm", ["M4", "DM2", "DM1"])
def test_modal_dm_interaction_matches_the_physical_model(mini_cfg, runners, wfs, dm):
    planes = plane_models(mini_cfg)
    basis = modal_basis(mini_cfg, planes[dm])
    ours = interaction_block(mini_cfg, wfs_geometry(mini_cfg, wfs), planes[dm], m2c=basis.m2c)
    err = {}
    for ov, runner in runners.items():
        theirs = _runner_block(mini_cfg, runner, wfs, dm, basis.m2c)
        err[ov] = np.linalg.norm(ours.modal - theirs) / np.linalg.norm(theirs)
    assert err[4] < 0.035, err
    assert err[4] < 0.65 * err[2] or err[4] < 0.01, err  # converges towards the closed form
