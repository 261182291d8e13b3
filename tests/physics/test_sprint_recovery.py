"""SPRINT recovers known DM mis-registrations on mini (acceptance of the estimator).

Units: shifts in subapertures (mini: 0.8 m = M4's pitch; DM2's pitch is 1.6 m, DM1's
2.4 m), rotation in degrees, magnification in percent; internally SI.

* Noise-free: the measured matrix is the closed-form model at the true point
  (``interaction_block(..., misregistration=true).zonal @ probe_m2c``), cold start
  (initial = none), automatic probes. Required: ≤ 0.01 subaperture, ≤ 0.01°, ≤ 0.05 %,
  valid and converged within 10 iterations and the configured re-centrings (default 4:
  the sensitivity follows the estimate, so the final covariance is that at the estimate).
* Noise 0.3 × the matrix's signal RMS per element, 20 seeds: |mean − true| ≤ 3 std/√N and
  the empirical spread / propagated uncertainty within [0.6, 1.6], per parameter.
* Independent model: the runner's ``PhysicalModel`` (DM surface sampled on the pupil grid,
  slopes by finite differences; its own ``Misregistration``), noise-free, M4 shifted by
  0.5 pitch (0.4 m). Measured recovery errors (oversampling 2, the default): shift
  ≤ 3e-4 subaperture, rotation ≤ 0.024° (the same 0.024° at zero mis-registration: the
  runner's sampling of the ±6.2° rotated lenslet arrays; it halves at oversampling 4),
  magnification ≤ 0.045 %. Asserted with about 2× margin: 2e-3 subaperture, 0.05°, 0.1 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.parameters import vector
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

SUBAP = 0.8  # m
Z = 30.0
DEG = math.radians(1.0)
NAMES = ("shift_x", "shift_y", "rotation", "magnification")
#: per-parameter scale to human units: subaperture, degree, percent
HUMAN = np.array([SUBAP, SUBAP, DEG, 0.01])


def _m(sx=0.0, sy=0.0, rot_deg=0.0, mag=0.0):
    return Misregistration(
        shift_x_m=sx * SUBAP,
        shift_y_m=sy * SUBAP,
        rotation_rad=math.radians(rot_deg),
        magnification=mag,
    )


CASES = {
    "shift 0.3": _m(sx=0.3),
    "rotation 1°": _m(rot_deg=1.0),
    "magnification 2 %": _m(mag=0.02),
    "off-grid": _m(sx=0.137, sy=-0.261, rot_deg=-0.73, mag=0.013),
    "shift 0.8 diagonal": _m(sx=0.8 / math.sqrt(2), sy=-0.8 / math.sqrt(2)),
    "rotation 3°": _m(rot_deg=3.0),
    "magnification 5 %": _m(mag=0.05),
    "shift 0.8 + 3° + 5 %": _m(sx=0.8, rot_deg=3.0, mag=0.05),
}


@pytest.fixture(scope="module")
def pairs(mini_cfg):
    planes = plane_models(mini_cfg)
    out = {}
    for wfs, dm in [("LGSWFS1", "M4"), ("LGSWFS1", "DM2"), ("LGSWFS4", "DM1")]:
        pm = planes[dm]
        basis = modal_basis(mini_cfg, pm)
        modes = probe_modes(mini_cfg, dm)
        out[(wfs, dm)] = (wfs_geometry(mini_cfg, wfs, Z), pm, basis, modes)
    return out


def _measured(cfg, pair, wfs, dm, true):
    geom, pm, basis, modes = pair
    p2c = probe_m2c(cfg, dm, basis, modes)
    m = np.asarray(interaction_block(cfg, geom, pm, misregistration=true).zonal @ p2c)
    return MeasuredInteraction(wfs, dm, modes, m, Z)


def _errors(est, true):
    return np.abs(vector(est.misregistration, NAMES) - vector(true, NAMES)) / HUMAN


PARAMS = [("LGSWFS1", "M4", c) for c in CASES] + [("LGSWFS1", "DM2", c) for c in CASES]
PARAMS += [("LGSWFS4", "DM1", c) for c in ("off-grid", "shift 0.8 + 3° + 5 %")]


@pytest.mark.parametrize(("wfs", "dm", "case"), PARAMS)
def test_noise_free_recovery_from_a_cold_start(mini_cfg, pairs, wfs, dm, case):
    true = CASES[case]
    pair = pairs[(wfs, dm)]
    est = estimate_pair(mini_cfg, _measured(mini_cfg, pair, wfs, dm, true), basis=pair[2])
    assert est.valid and est.converged, est.reason
    assert est.iterations <= 10
    assert est.recentrings <= mini_cfg.misregistration.max_recentrings
    err = _errors(est, true)  # subaperture, subaperture, degree, percent
    assert err[0] <= 0.01 and err[1] <= 0.01, err
    assert err[2] <= 0.01, err
    assert err[3] <= 0.05, err


@pytest.mark.parametrize(("dm", "given"), [("M4", True), ("DM2", False)])
def test_noise_unbiased_and_uncertainty_calibrated(mini_cfg, pairs, dm, given):
    """20 seeds of white noise, σ = 0.3 × RMS of the noise-free matrix; ``noise_rms`` given
    (M4) or left to the fit residual (DM2)."""
    wfs, n = "LGSWFS1", 20
    true = CASES["off-grid"]
    pair = pairs[(wfs, dm)]
    clean = _measured(mini_cfg, pair, wfs, dm, true)
    sigma = 0.3 * float(np.sqrt(np.mean(clean.matrix**2)))
    vals, stds = [], []
    for seed in range(n):
        rng = np.random.default_rng(1000 + seed)
        noisy = clean.matrix + sigma * rng.standard_normal(clean.matrix.shape)
        meas = MeasuredInteraction(
            wfs, dm, clean.probe_modes, noisy, Z, noise_rms=sigma if given else None
        )
        est = estimate_pair(mini_cfg, meas, basis=pair[2])
        assert est.valid, est.reason
        vals.append(est.values)
        stds.append(est.std)
    vals, stds = np.array(vals), np.array(stds)
    spread = vals.std(axis=0, ddof=1)
    propagated = np.sqrt(np.mean(stds**2, axis=0))
    bias = np.abs(vals.mean(axis=0) - vector(true, NAMES))
    assert np.all(bias <= 3 * spread / math.sqrt(n)), (bias / HUMAN, spread / HUMAN)
    ratio = spread / propagated
    assert np.all((ratio >= 0.6) & (ratio <= 1.6)), ratio


@pytest.fixture(scope="module")
def runner(mini_cfg):
    """The runner with M4 truly shifted by 0.5 pitch (0.4 m along x), noise off."""
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
    from morfeo_calib.runner.propagation import Misregistration as RunnerMisregistration

    opt = RunnerOptions(
        noise=False,
        duration_s=0.01,
        dm_misregistration={"M4": RunnerMisregistration(shift_x_m=0.4)},
    )
    return PhysicalModel(mini_cfg, zenith_angle_deg=Z, seed=0, options=opt)


@pytest.mark.parametrize("wfs", ["LGSWFS1", "LGSWFS3"])
def test_recovery_from_the_runners_independent_model(mini_cfg, pairs, runner, wfs):
    """M4 shifted by 0.5 pitch (0.4 m) in the runner; tolerances in the module docstring."""
    _, _, basis, modes = pairs[("LGSWFS1", "M4")]
    p2c = probe_m2c(mini_cfg, "M4", basis, modes)
    m = runner.dm_to_slopes[runner.slope_slices[wfs]][:, runner.command_slices["M4"]] @ p2c
    est = estimate_pair(mini_cfg, MeasuredInteraction(wfs, "M4", modes, m, Z), basis=basis)
    assert est.valid and est.converged, est.reason
    err = _errors(est, Misregistration(shift_x_m=0.4))
    assert err[0] <= 2e-3 and err[1] <= 2e-3, err  # subaperture
    assert err[2] <= 0.05, err  # degree
    assert err[3] <= 0.1, err  # percent
