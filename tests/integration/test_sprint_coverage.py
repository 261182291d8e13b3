"""Issue 30: a SPRINT pair estimate's 1σ covers the error ~68 % of the time over random
mis-registrations, the model error included.

Each draw is one full :func:`~morfeo_calib.misregistration.estimator.estimate_pair` run
on a push-pull measured on the **runner's independent model** (mini, LGSWFS1 × M4, 30°
zenith, the runner's own WFS noise and its stated repeatability, two push-pull pairs)
with M4 truly at a random mis-registration (shifts ±0.4 m = ±0.5 pitch, rotation ±1°,
magnification ±1 %); the truth is the runner's placement, not the estimator's model.
The runner's model differs from the estimator's, so the error has a bias the noise
alone does not explain (noise-only σ: 43 % of the magnification errors within 1σ); the
pair covariance adds ``misregistration.model_bias_pitch``.

Tolerance: the fraction of |error| < 1σ over 40 draws has a binomial sampling error
``√(0.68·0.32/40) ≈ 0.074``; 55–80 % is about ±1.7 of it around 68 % (a 1σ that is
20 % too small gives ~59 %, 20 % too large ~79 %). Noise-free (``--no-noise``, a stated
zero noise): the error is the model bias alone; its RMS over the reported σ must lie
within a factor 2 of 1 (it was 7–31 with the noise-only σ).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.misregistration.campaign import measure_from_runner
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.modes.planes import modal_basis, plane_models

WFS, DM, ZENITH = "LGSWFS1", "M4", 30.0
N_DRAWS = 40


def _draws(cfg, noise: bool, n: int, seed: int):
    basis = modal_basis(cfg, plane_models(cfg)[DM])
    rng = np.random.default_rng(seed)
    z, unverified = [], []
    for k in range(n):
        true = DMMisregistration(
            shift_x_m=rng.uniform(-0.4, 0.4),
            shift_y_m=rng.uniform(-0.4, 0.4),
            rotation_deg=rng.uniform(-1.0, 1.0),
            magnification=rng.uniform(-0.01, 0.01),
        )
        truth = np.array(
            [true.shift_x_m, true.shift_y_m, math.radians(true.rotation_deg), true.magnification]
        )
        val = cfg.validation.model_copy(update={"true_dm_misregistration": {DM: true}})
        (meas,) = measure_from_runner(
            cfg.model_copy(update={"validation": val}), ZENITH, seed=seed + k, noise=noise,
            repeats=2, amplitude_m=500e-9, wfs_names=[WFS], dm_names=[DM], bases={DM: basis},
        )  # fmt: skip
        est = estimate_pair(cfg, meas, basis=basis)
        assert est.valid, est.reason
        assert est.parameters == ("shift_x", "shift_y", "rotation", "magnification")
        z.append((est.values - truth) / est.std)
        unverified.append(est.unverified)
    return np.array(z), unverified


@pytest.mark.slow
def test_one_sigma_covers_68_percent_of_the_errors_with_the_runner_noise(mini_cfg):
    z, unverified = _draws(mini_cfg, True, N_DRAWS, 300)
    assert unverified == [None] * N_DRAWS  # the runner states its noise: χ²-checked
    coverage = np.mean(np.abs(z) < 1.0, axis=0)
    assert np.all((0.55 <= coverage) & (coverage <= 0.80)), coverage


@pytest.mark.slow
def test_a_noise_free_estimate_reports_the_model_error(mini_cfg):
    z, unverified = _draws(mini_cfg, False, 12, 900)
    assert unverified == [None] * 12  # a stated zero noise is a statement
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((0.5 <= rms) & (rms <= 2.0)), rms
