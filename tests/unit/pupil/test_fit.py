"""The least-squares pupil fit (pupil/fit.py) and its verdict (pupil/product.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.pupil.fit import BadFlux, FluxMap, fit_pupil, model_flux
from morfeo_calib.pupil.product import edge_displacement_subap, verdict
from morfeo_calib.sensors.lenslets import PupilImage

TRUTH = PupilImage(0.3, -0.12, 0.012, -0.006, 0.004)


@pytest.fixture(scope="module")
def lgs(mini_cfg):
    w = mini_cfg.wfs[0]
    return derived.lenslet_grid(mini_cfg, w), derived.pupil(mini_cfg)


def test_noise_free_model_map_is_recovered_exactly(lgs):
    grid, pup = lgs
    flux = model_flux(grid, pup, TRUTH, 1900.0)
    fit = fit_pupil(FluxMap("LGSWFS1", flux, np.full_like(flux, 5.0)), grid, pup)
    assert fit.converged
    assert fit.image.values() == pytest.approx(TRUTH.values(), abs=1e-7)
    assert fit.scale == pytest.approx(1900.0, rel=1e-8)
    assert fit.chi2_per_dof < 1e-10


def test_reported_sigma_matches_the_spread(lgs):
    """Shift-only fits of 24 noisy maps (photon + read noise): the spread of the
    estimates agrees with the reported 1σ (within the sampling error of 24 draws, ±30 %)."""
    grid, pup = lgs
    flux = model_flux(grid, pup, PupilImage(0.3, -0.12), 1900.0)
    std = np.sqrt(flux + 49.0)
    rng = np.random.default_rng(7)
    est, sig = [], []
    for _ in range(24):
        noisy = flux + std * rng.standard_normal(flux.shape)
        fit = fit_pupil(FluxMap("LGSWFS1", noisy, std), grid, pup, ("shift_x", "shift_y"))
        est.append(fit.image.shift_x)
        sig.append(fit.std_of("shift_x"))
    ratio = np.std(est, ddof=1) / np.mean(sig)
    assert 0.7 < ratio < 1.3, ratio
    assert abs(np.mean(est) - 0.3) < 4 * np.mean(sig) / np.sqrt(24)


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("flux", np.ones((9, 9)), "flux has shape (9, 9)"),
        ("flux", np.full((10, 10), np.nan), "flux[0, 0] is not finite"),
        ("std", np.zeros((10, 10)), "std[0, 0] = 0 must be > 0"),
        ("flux", np.zeros((10, 10)), "no light"),
    ],
)
def test_bad_maps_are_refused_naming_the_field(lgs, field, value, words):
    grid, pup = lgs
    good = {"flux": np.ones((10, 10)), "std": np.ones((10, 10))}
    good[field] = value
    with pytest.raises(BadFlux, match=re.escape(words)):
        fit_pupil(FluxMap("LGSWFS1", good["flux"], good["std"]), grid, pup)


def test_unknown_parameter_is_refused(lgs):
    grid, pup = lgs
    m = FluxMap("LGSWFS1", np.ones((10, 10)), np.ones((10, 10)))
    with pytest.raises(BadFlux, match="rotation"):
        fit_pupil(m, grid, pup, ("shift_x", "rotation"))


def test_a_map_the_model_cannot_explain_is_invalid(mini_cfg, lgs):
    """A uniform map (no pupil edge): χ²/dof far above the limit, the verdict says so."""
    grid, pup = lgs
    flux = model_flux(grid, pup, TRUTH, 1900.0)
    flux[3:7, 3:7] *= 1.5  # a bright patch no registration produces
    fit = fit_pupil(FluxMap("LGSWFS1", flux, np.sqrt(flux + 49.0)), grid, pup)
    v = verdict(mini_cfg, fit)
    assert not v.valid and "χ²/dof" in v.reason


def test_edge_displacement_of_shift_and_magnification():
    assert edge_displacement_subap(PupilImage(0.3, 0.4), PupilImage(), 5.0) == pytest.approx(0.5)
    assert edge_displacement_subap(PupilImage(magnification=0.01), PupilImage(), 5.0) == (
        pytest.approx(0.05)
    )
