"""Issue 30: the χ² test of a SPRINT pair estimate needs a noise statement, and has two
sides.

The measurement is the interaction model itself (``interaction_block``, the zonal
interaction of the DM at the true placement — not the estimator's meta-sensitivity),
with M4 truly carrying an **unfitted 5 % anamorphosis** (``parameters`` are shifts,
rotation, magnification) or none, plus Gaussian noise of a known RMS. Whatever the
noise statement, a wrong model must never be applied unchecked:

* no statement: the χ² test cannot be made → the estimate is ``unverified`` (not
  applied automatically), never silently accepted;
* a stated zero: a statement — the residual is judged against the model-error floor
  alone, and the 5 % anamorphosis fails it;
* a stated noise ×10 too large: χ²/dof ≈ 0.01, below the lower bound → invalid (the
  noise statement is wrong), with or without the model error;
* the right noise: the anamorphosis fails the upper bound; the correct model passes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.misregistration.verdict import chi2_bounds, false_alarm
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

WFS, DM, Z = "LGSWFS1", "M4", 30.0
BASE = dict(shift_x_m=0.2, shift_y_m=-0.1, rotation_rad=math.radians(0.3), magnification=0.003)


@pytest.fixture(scope="module")
def model(mini_cfg):
    pm = plane_models(mini_cfg)[DM]
    basis = modal_basis(mini_cfg, pm)
    geom = wfs_geometry(mini_cfg, WFS, Z)
    modes = probe_modes(mini_cfg, DM)
    p2c = probe_m2c(mini_cfg, DM, basis, modes)

    def measure(anamorphosis: float) -> np.ndarray:
        true = Misregistration(**BASE, anamorphosis_0=anamorphosis)
        return np.asarray(interaction_block(mini_cfg, geom, pm, misregistration=true).zonal @ p2c)

    return basis, modes, {a: measure(a) for a in (0.0, 0.05)}


def _estimate(cfg, model, anamorphosis, noise_rel, stated_rel, seed=3):
    basis, modes, clean = model
    m0 = clean[anamorphosis]
    rms = float(np.sqrt(np.mean(m0**2)))
    m = m0 + np.random.default_rng(seed).standard_normal(m0.shape) * noise_rel * rms
    stated = None if stated_rel is None else stated_rel * rms
    return estimate_pair(cfg, MeasuredInteraction(WFS, DM, modes, m, Z, stated), basis=basis)


def test_the_bounds_are_the_chi2_quantiles_at_the_false_alarm_probability():
    """Against the Wilson–Hilferty approximation (χ²/k ≈ (1 − 2/9k + z√(2/9k))³), an
    independent formula accurate to < 1 % at these dof, and the Gaussian limit."""
    p = false_alarm(5.0)
    assert p == pytest.approx(5.733e-7, rel=1e-3)
    z = norm.isf(0.5 * p)
    for dof in (200, 500, 3000):
        lo, hi = chi2_bounds(dof, 5.0)
        c = 2.0 / (9.0 * dof)
        assert hi == pytest.approx((1 - c + z * math.sqrt(c)) ** 3, rel=1e-2)
        assert lo == pytest.approx((1 - c - z * math.sqrt(c)) ** 3, rel=1e-2)
        assert lo < 1.0 < hi
    assert chi2_bounds(0, 5.0) == (0.0, math.inf)


def test_without_a_noise_statement_an_unfitted_anamorphosis_is_not_applied_unchecked(
    mini_cfg, model
):
    est = _estimate(mini_cfg, model, 0.05, 0.06, None)
    assert est.chi2_per_dof is None
    assert not est.valid or est.unverified is not None  # never valid *and* verified
    assert est.unverified and "no noise statement" in est.unverified
    ok = _estimate(mini_cfg, model, 0.0, 0.06, None)
    assert ok.valid and ok.unverified is not None


def test_a_stated_zero_noise_is_a_statement(mini_cfg, model):
    bad = _estimate(mini_cfg, model, 0.05, 0.0, 0.0)
    assert not bad.valid and bad.unverified is None
    assert "χ²/dof" in bad.reason and bad.chi2_per_dof > bad.chi2_limit
    good = _estimate(mini_cfg, model, 0.0, 0.0, 0.0)
    assert good.valid and good.unverified is None, good.reason
    assert good.chi2_per_dof <= good.chi2_limit
    assert np.all(good.std > 0)  # the model error's 1σ, not zero


@pytest.mark.parametrize("anamorphosis", [0.0, 0.05])
def test_an_overstated_noise_is_caught_by_the_lower_bound(mini_cfg, model, anamorphosis):
    est = _estimate(mini_cfg, model, anamorphosis, 0.06, 0.6)
    assert not est.valid
    assert est.chi2_noise_per_dof < est.chi2_lower < 1.0
    assert "overstated noise" in est.reason


def test_the_right_noise_passes_the_model_and_fails_the_anamorphosis(mini_cfg, model):
    good = _estimate(mini_cfg, model, 0.0, 0.06, 0.06)
    assert good.valid and good.unverified is None, good.reason
    assert good.chi2_lower <= good.chi2_noise_per_dof and good.chi2_per_dof <= good.chi2_limit
    bad = _estimate(mini_cfg, model, 0.05, 0.06, 0.06)
    assert not bad.valid and "χ²/dof" in bad.reason
