"""The reported 1σ of a SPRINT pair estimate is calibrated: spread / reported σ in
0.9–1.1, for uniform and per-probe noise, 0.3 and 1.0 pitch from the working point.

Linearised check (one estimator run per case, the spread from 2000 noise draws): the
estimator's fixed point is, to first order in the noise, the weighted least squares
``δp = (ΣᵀWΣ)⁻¹ΣᵀW vec(n / g)`` with ``Σ`` the gain-free sensitivity **at the truth**
(computed here independently of the estimator's own re-centrings) and ``W`` its weights
(stated noise ⊕ model-error floor). Its spread over the draws is what a campaign of
measurements would give; the covariance the estimator reports for one noisy measurement
must match it. A covariance taken from a stale sensitivity (a re-centring 0.5 pitch
away) or a scalar noise standing for probes of different noise misses by 10–40 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import wfs_geometry
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.metric import displacement_pitch
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.misregistration.sensitivity import meta_sensitivity, vec
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

WFS, DM, Z = "LGSWFS1", "M4", 30.0
TRUTHS = {
    0.3: Misregistration(shift_x_m=0.2, shift_y_m=-0.1, rotation_rad=math.radians(0.3)),
    1.0: Misregistration(shift_x_m=0.62, shift_y_m=-0.3, rotation_rad=math.radians(1.0)),
}
N_DRAWS = 2000


@pytest.fixture(scope="module")
def setup(mini_cfg):
    plane = plane_models(mini_cfg)[DM]
    basis = modal_basis(mini_cfg, plane)
    modes = probe_modes(mini_cfg, DM)
    return (
        plane,
        basis,
        modes,
        probe_m2c(mini_cfg, DM, basis, modes),
        wfs_geometry(mini_cfg, WFS, Z),
    )


@pytest.mark.parametrize("pitch", [0.3, 1.0])
@pytest.mark.parametrize("kind", ["uniform", "per-probe"])
def test_spread_over_reported_sigma(mini_cfg, setup, pitch, kind):
    plane, basis, modes, p2c, geom = setup
    true = TRUTHS[pitch]
    assert displacement_pitch(mini_cfg, DM, true, Misregistration()) == pytest.approx(
        pitch, abs=0.1
    )
    names = mini_cfg.misregistration.parameters
    ms = meta_sensitivity(mini_cfg, geom, plane, p2c, true, names)
    d = ms.model
    rms = float(np.sqrt(np.mean(d**2)))
    n_probes = d.shape[1]
    scale = np.ones(n_probes) if kind == "uniform" else np.linspace(0.3, 1.7, n_probes)
    sigma = 0.3 * rms * scale
    rng = np.random.default_rng(17)
    noisy = d + rng.standard_normal(d.shape) * sigma[None, :]
    stated = float(sigma[0]) if kind == "uniform" else sigma
    est = estimate_pair(
        mini_cfg, MeasuredInteraction(WFS, DM, modes, noisy, Z, stated), basis=basis
    )
    assert est.valid, est.reason
    # linearised campaign: weighted least squares at the truth, the estimator's weights
    f = mini_cfg.misregistration.model_error_floor
    s2 = sigma**2 + (f * np.sqrt(np.mean(d**2, axis=0))) ** 2
    w = vec(np.broadcast_to(1.0 / s2[None, :], d.shape))
    sig = ms.gain_free(d)
    solve = np.linalg.solve((sig.T * w) @ sig, sig.T * w)
    noise = rng.standard_normal((N_DRAWS, *d.shape)) * sigma[None, None, :]
    # first-order gain normalisation: each column's noise without its model component
    proj = np.einsum("kij,ij->kj", noise, d) / np.einsum("ij,ij->j", d, d)
    noise = noise - proj[:, None, :] * d[None, :, :]
    draws = np.stack([solve @ vec(n) for n in noise])
    ratio = draws.std(axis=0, ddof=1) / est.std
    assert np.all((ratio > 0.9) & (ratio < 1.1)), dict(zip(names, ratio.round(3), strict=True))
