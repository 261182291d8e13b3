"""SPRINT estimator: refusals, invalid outcomes and bookkeeping (SI units; M4 pitch 0.8 m)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.misregistration.estimator import MAX_STEP_PITCH, estimate_pair
from morfeo_calib.misregistration.measurement import BadMeasurement, MeasuredInteraction
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

WFS, DM, Z = "LGSWFS1", "M4", 30.0
TRUE = Misregistration(shift_x_m=0.24, shift_y_m=-0.1, rotation_rad=math.radians(0.5))


@pytest.fixture(scope="module")
def setup(mini_cfg):
    pm = plane_models(mini_cfg)[DM]
    basis = modal_basis(mini_cfg, pm)
    geom = wfs_geometry(mini_cfg, WFS, Z)
    return pm, basis, geom


def _measure(cfg, setup, true, modes=None):
    pm, basis, geom = setup
    modes = probe_modes(cfg, DM) if modes is None else tuple(modes)
    p2c = probe_m2c(cfg, DM, basis, modes)
    m = np.asarray(interaction_block(cfg, geom, pm, misregistration=true).zonal @ p2c)
    return MeasuredInteraction(WFS, DM, modes, m, Z)


def _with(meas, matrix, **kw):
    return MeasuredInteraction(
        meas.wfs, meas.dm, meas.probe_modes, matrix, meas.zenith_angle_deg, **kw
    )


def _settings(cfg, **kw):
    return cfg.misregistration.model_copy(update=kw)


@pytest.fixture(scope="module")
def good(mini_cfg, setup):
    return _measure(mini_cfg, setup, TRUE)


def test_bad_inputs_are_refused(mini_cfg, setup, good):
    _, basis, _ = setup
    m = good.matrix
    nan = m.copy()
    nan[3, 2] = np.nan
    for bad, match in [
        (np.zeros_like(m), "all zeros"),
        (nan, "non-finite"),
        (m[:-2], "shape"),
        (m[:, :-1], "shape"),
    ]:
        with pytest.raises(BadMeasurement, match=match):
            estimate_pair(mini_cfg, _with(good, bad), basis=basis)
    wrong_dm = MeasuredInteraction(WFS, "L0", good.probe_modes, m, Z)
    with pytest.raises(BadMeasurement, match="not a DM"):
        estimate_pair(mini_cfg, wrong_dm, basis=basis)
    outside = MeasuredInteraction(WFS, DM, (2, 3, 99), m[:, :3], Z)
    with pytest.raises(BadMeasurement, match="outside the basis"):
        estimate_pair(mini_cfg, outside, basis=basis)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pure_noise_is_refused(mini_cfg, setup, good, seed):
    """Gaussian noise of the signal's RMS: correlation ~0 (≤ 0.1) → refused with the value."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(good.matrix.shape) * np.sqrt(np.mean(good.matrix**2))
    with pytest.raises(BadMeasurement, match=r"correlation with the model -?0\.\d+ < 0\.5"):
        estimate_pair(mini_cfg, _with(good, noise), basis=setup[1])


def test_inverted_sign_is_refused(mini_cfg, setup, good):
    with pytest.raises(BadMeasurement, match="correlation"):
        estimate_pair(mini_cfg, _with(good, -good.matrix), basis=setup[1])
    flipped = good.matrix.copy()
    flipped[:, 4] *= -1  # one probe of the wrong sign: mean correlation passes, the gain not
    with pytest.raises(BadMeasurement, match="opposite sign"):
        estimate_pair(mini_cfg, _with(good, flipped), basis=setup[1])


def test_recovers_with_per_probe_gains_and_records_history(mini_cfg, setup, good):
    """Column gains 0.6…1.4 (optical gains) do not bias the geometry; they are returned."""
    gains = np.linspace(0.6, 1.4, good.matrix.shape[1])
    est = estimate_pair(mini_cfg, _with(good, good.matrix * gains), basis=setup[1])
    assert est.valid and est.converged and est.reason == ""
    np.testing.assert_allclose(est.optical_gains, gains, rtol=1e-6)
    assert abs(est.misregistration.shift_x_m - TRUE.shift_x_m) < 1e-5  # m
    assert abs(est.misregistration.rotation_rad - TRUE.rotation_rad) < 1e-6  # rad
    assert est.parameters == ("shift_x", "shift_y", "rotation", "magnification")
    assert len(est.history) == est.iterations
    h = est.history[0]
    assert set(h) >= {"parameters", "step", "residual", "recentred"}
    assert set(h["parameters"]) == set(est.parameters)
    assert est.history[-1]["residual"] < 1e-6
    assert est.signal_correlation > 0.9 and est.covariance.shape == (4, 4)


def test_unestimated_parameters_keep_the_initial_value(mini_cfg, setup):
    true = Misregistration(shift_x_m=0.2, shift_y_m=0.1, rotation_rad=0.01, magnification=0.004)
    meas = _measure(mini_cfg, setup, true)
    initial = Misregistration(rotation_rad=0.01, magnification=0.004, anamorphosis_0=0.0)
    est = estimate_pair(
        mini_cfg,
        meas,
        basis=setup[1],
        initial=initial,
        settings=_settings(mini_cfg, parameters=("shift_x", "shift_y")),
    )
    assert est.valid and est.parameters == ("shift_x", "shift_y")
    assert est.misregistration.rotation_rad == 0.01
    assert est.misregistration.magnification == 0.004
    assert abs(est.misregistration.shift_x_m - 0.2) < 1e-6
    assert abs(est.misregistration.shift_y_m - 0.1) < 1e-6
    assert est.covariance.shape == (2, 2)


def test_covariance_scales_with_the_given_noise(mini_cfg, setup, good):
    """Without a model-error floor and model bias the covariance is the noise's, ∝ σ²;
    with the floor the weights change a little, the propagated noise stays that of the
    stated σ."""
    flat = _settings(mini_cfg, model_error_floor=0.0, model_bias_pitch={})
    est = [
        estimate_pair(
            mini_cfg, _with(good, good.matrix, noise_rms=n), basis=setup[1], settings=flat
        )
        for n in (0.01, 0.03)
    ]
    a, b = est
    # (the Huber weights of the first iterations depend on σ: paths, and the converged
    # points, differ by ≲ the convergence tolerance of 1e-4 pitch)
    np.testing.assert_allclose(b.covariance, 9 * a.covariance, rtol=1e-3, atol=1e-3 * 9 * 3e-7)
    floored = estimate_pair(
        mini_cfg,
        _with(good, good.matrix, noise_rms=0.01),
        basis=setup[1],
        settings=_settings(mini_cfg, model_bias_pitch={}),
    )
    np.testing.assert_allclose(floored.std, a.std, rtol=0.5)
    # the model bias adds in quadrature, per parameter (shifts b·pitch, angles b·pitch/r_max)
    biased = estimate_pair(mini_cfg, _with(good, good.matrix, noise_rms=0.01), basis=setup[1])
    from morfeo_calib.misregistration.metric import dm_frame

    frame = dm_frame(mini_cfg, good.dm)
    extra = frame.pitch_std(biased.parameters, mini_cfg.misregistration.model_bias_pitch)
    np.testing.assert_allclose(biased.covariance - floored.covariance, np.diag(extra**2),
                               rtol=1e-6, atol=1e-3 * float(np.max(extra**2)))  # fmt: skip
    assert np.all(np.linalg.eigvalsh(a.covariance) > 0)
    # noise-free and no noise_rms given: the residual-based noise is ≈ 0, the 1σ is the
    # model error alone, and without a noise statement the estimate is unverified
    c = estimate_pair(mini_cfg, good, basis=setup[1])
    np.testing.assert_allclose(c.std, extra, rtol=1e-3)
    assert c.valid and c.unverified is not None and "no noise statement" in c.unverified


def test_step_outside_the_capture_range_is_invalid(mini_cfg, setup, good):
    est = estimate_pair(
        mini_cfg, good, basis=setup[1], settings=_settings(mini_cfg, capture_range_pitch=0.2)
    )
    assert not est.valid and not est.converged
    assert "capture range" in est.reason


def test_a_far_first_step_is_limited_to_the_trust_radius(mini_cfg, setup):
    """0.8 subaperture diagonal shift, −3°, −5 % (1.16 pitch of M4): the first full step
    overshoots to 1.55 pitch; limited to 0.5 pitch per step the iterations walk to the
    truth (5 iterations, 3 re-centrings with the default budget of 4)."""
    s = 0.8 * 0.8 / math.sqrt(2)
    true = Misregistration(
        shift_x_m=-s, shift_y_m=s, rotation_rad=math.radians(-3), magnification=-0.05
    )
    est = estimate_pair(mini_cfg, _measure(mini_cfg, setup, true), basis=setup[1])
    assert est.valid and est.converged and est.iterations <= 10
    assert est.recentrings <= mini_cfg.misregistration.max_recentrings
    assert max(h["step_pitch"] for h in est.history) <= 1.01 * MAX_STEP_PITCH  # ~linear
    err = est.values - np.array([-s, s, math.radians(-3), -0.05])
    assert np.all(np.abs(err[:2]) < 0.01 * 0.8) and abs(math.degrees(err[2])) < 0.01
    assert abs(err[3]) < 5e-4


def test_truth_beyond_the_capture_range_is_invalid(mini_cfg, setup):
    """1.0-pitch shift with a 0.8-pitch capture range: the walk leaves the range."""
    meas = _measure(mini_cfg, setup, Misregistration(shift_x_m=0.8))
    settings = _settings(mini_cfg, capture_range_pitch=0.8)
    est = estimate_pair(mini_cfg, meas, basis=setup[1], settings=settings)
    assert not est.valid and "capture range" in est.reason


def test_divergence_is_invalid(mini_cfg, setup, monkeypatch):
    """High-order probes (modes 55…71), a 0.5-pitch shift, no re-centring and no trust
    region: the chord iterations with the zero-point sensitivity move away; the residual
    grows. (With the trust region the same case converges.)"""
    import morfeo_calib.misregistration.estimator as est_mod

    true = Misregistration(shift_x_m=0.4, shift_y_m=0.08)
    meas = _measure(mini_cfg, setup, true, modes=range(55, 72))
    settings = _settings(mini_cfg, max_recentrings=0)
    monkeypatch.setattr(est_mod, "MAX_STEP_PITCH", math.inf)
    est = estimate_pair(mini_cfg, meas, basis=setup[1], settings=settings)
    assert not est.valid and "divergence" in est.reason
    assert est.history[-1]["residual"] > est.history[-2]["residual"]


def test_no_convergence_within_the_budget_is_invalid(mini_cfg, setup, good):
    est = estimate_pair(
        mini_cfg, good, basis=setup[1], settings=_settings(mini_cfg, max_iterations=1)
    )
    assert not est.valid and not est.converged and est.iterations == 1
    assert "no convergence within 1 iterations" in est.reason


def test_chi2_says_whether_the_model_explains_the_measurement(mini_cfg, setup, good):
    """Noise of the stated RMS: χ²/dof ≈ 1 without a model-error floor, σ²/(σ² + f²)
    with it. An 8 % anamorphosis the estimate leaves out: the fit stalls, biased, and
    χ²/dof beyond its limit makes the estimate invalid (with the reason)."""
    rng = np.random.default_rng(4)
    rms = float(np.sqrt(np.mean(good.matrix**2)))
    sigma = 0.05 * rms
    noisy = _with(good, good.matrix + rng.normal(0.0, sigma, good.matrix.shape), noise_rms=sigma)
    flat = _settings(mini_cfg, model_error_floor=0.0)
    est = estimate_pair(mini_cfg, noisy, basis=setup[1], settings=flat)
    assert est.valid and 0.9 < est.chi2_per_dof < 1.1 and est.chi2_per_dof < est.chi2_limit
    est = estimate_pair(mini_cfg, noisy, basis=setup[1])
    assert est.valid and est.chi2_per_dof < 1.0
    bent = _measure(mini_cfg, setup, TRUE.with_(anamorphosis_0=0.08))
    bent = _with(bent, bent.matrix + rng.normal(0.0, sigma, bent.matrix.shape), noise_rms=sigma)
    est = estimate_pair(mini_cfg, bent, basis=setup[1])
    assert est.chi2_per_dof > 10
    assert not est.valid and "χ²/dof" in est.reason and "anamorphosis" in est.reason
    assert estimate_pair(mini_cfg, good, basis=setup[1]).chi2_per_dof is None  # no noise given
