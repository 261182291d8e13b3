"""The runner's true pupil image and the pupil fit: the acceptance of issue 19.

A pupil image shifted by 0.3 subaperture on LGSWFS1 in the runner's truth
(``validation.true_wfs_pupil``, the runner's own map, ``runner/sh_model``) is estimated
from the runner's flux map (``runner/pupil_flux``: point sampling of the true pupil,
photon and read noise over 100 frames) by the closed-form fit (``pupil/fit``), and once
applied the interaction model agrees with the runner's own interaction.

Metric of the agreement: the relative Frobenius error ‖D_model − D_runner‖ / ‖D_runner‖
of the modal (WFS, M4) block, the metric of ``test_interaction_vs_runner``; the runner's
finite-difference sampling error sets the floor, measured on the same pair without any
pupil displacement.
"""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.config.models import PupilRegistration
from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.pupil.apply import as_config
from morfeo_calib.pupil.fit import FluxMap, fit_pupil
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.pupil_flux import flux_map, lit_fraction
from morfeo_calib.runner.sh_model import TruePupilImage
from morfeo_calib.sensors.lenslets import PupilImage
from morfeo_calib.sensors.pupil_flux import annulus_fraction

SHIFT = 0.3


def _with_truth(cfg, **truth):
    val = cfg.validation.model_copy(
        update={"true_wfs_pupil": {k: PupilRegistration(**v) for k, v in truth.items()}}
    )
    return cfg.model_copy(update={"validation": val})


def _with_registration(cfg, wfs, reg: PupilRegistration):
    ws = tuple(
        w.model_copy(update={"pupil_registration": reg}) if w.name == wfs else w for w in cfg.wfs
    )
    return cfg.model_copy(update={"wfs": ws})


def test_runner_map_is_the_pipeline_map_written_independently(mini_cfg):
    """Two implementations of one convention: the runner's TruePupilImage and the
    pipeline's LensletGrid map the same lenslet points to the same pupil points."""
    w = mini_cfg.wfs[1]
    img = PupilImage(0.3, -0.2, 0.02, 0.01, -0.015)
    registered = _with_registration(mini_cfg, w.name, as_config(img))
    grid = derived.lenslet_grid(registered, registered.wfs[1])
    u, v = grid.centres_local()
    true = TruePupilImage(0.3, -0.2, 0.02, 0.01, -0.015)
    x_r, y_r = true.lenslet_to_pupil(u, v, np.deg2rad(w.lenslet_rotation_deg), grid.pitch)
    x_p, y_p = grid.to_pupil(u, v)
    assert np.allclose(x_r, x_p, atol=1e-13) and np.allclose(y_r, y_p, atol=1e-13)
    # and the runner's point-sampled flux fractions follow the closed form
    frac = lit_fraction(mini_cfg, w, true, samples=64)
    exact = annulus_fraction(grid, derived.pupil(mini_cfg), spiders=True)
    assert np.abs(frac - exact).max() < 0.02
    assert np.abs(frac - exact).mean() < 2e-3


@pytest.fixture(scope="module")
def estimate(mini_cfg):
    cfg = _with_truth(mini_cfg, LGSWFS1={"shift_x_subap": SHIFT})
    f, s = flux_map(cfg, "LGSWFS1", frames=100, rng=np.random.default_rng(11))
    w = cfg.wfs[0]
    return cfg, fit_pupil(
        FluxMap("LGSWFS1", f, s), derived.lenslet_grid(cfg, w), derived.pupil(cfg)
    )


def test_a_shift_of_0p3_subaperture_is_estimated_to_0p02(estimate):
    _, fit = estimate
    assert fit.converged
    err = np.hypot(fit.image.shift_x - SHIFT, fit.image.shift_y)
    assert err <= 0.02
    assert abs(fit.image.shift_x - SHIFT) < 5 * fit.std_of("shift_x")
    assert abs(fit.image.magnification) < 5 * fit.std_of("magnification")
    assert fit.chi2_per_dof < 1.5


def _modal_error(cfg, runner, wfs="LGSWFS1", dm="M4"):
    planes = plane_models(cfg)
    basis = modal_basis(cfg, planes[dm])
    ours = interaction_block(cfg, wfs_geometry(cfg, wfs), planes[dm], m2c=basis.m2c).modal
    theirs = runner.dm_to_slopes[runner.slope_slices[wfs]][:, runner.command_slices[dm]]
    theirs = theirs @ basis.m2c
    return np.linalg.norm(ours - theirs) / np.linalg.norm(theirs)


def test_once_applied_the_interaction_agrees_with_the_runner(mini_cfg, estimate):
    cfg, fit = estimate
    opt = RunnerOptions(noise=False, duration_s=0.01)
    floor = _modal_error(mini_cfg, PhysicalModel(mini_cfg, seed=1, options=opt))
    nominal = _modal_error(cfg, PhysicalModel(cfg, seed=1, options=opt))
    applied_cfg = _with_registration(cfg, "LGSWFS1", as_config(fit.image))
    applied = _modal_error(applied_cfg, PhysicalModel(applied_cfg, seed=1, options=opt))
    assert nominal > 0.3  # the unregistered model is far off (0.45 measured)
    assert applied < 1.1 * floor, (applied, floor)  # at the runner's own sampling floor
