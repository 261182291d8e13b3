"""Meta-sensitivity (units: rad of slope per m RMS of mode per SI unit of parameter)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import (
    default_steps,
    interaction_block,
    misregistration_sensitivities,
    wfs_geometry,
)
from morfeo_calib.misregistration.parameters import FIELD
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.misregistration.sensitivity import meta_sensitivity, model_matrix, vec
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

NAMES = ("shift_x", "shift_y", "rotation", "magnification")
WP = Misregistration(shift_x_m=0.1, shift_y_m=-0.05, rotation_rad=0.005, magnification=0.01)


@pytest.fixture(scope="module")
def pair(mini_cfg):
    pm = plane_models(mini_cfg)["DM2"]
    basis = modal_basis(mini_cfg, pm)
    p2c = probe_m2c(mini_cfg, "DM2", basis, probe_modes(mini_cfg, "DM2"))
    geom = wfs_geometry(mini_cfg, "LGSWFS1", 30.0)
    return geom, pm, p2c, meta_sensitivity(mini_cfg, geom, pm, p2c, WP, NAMES)


def test_model_matrix_is_the_modal_block(mini_cfg, pair):
    geom, pm, p2c, ms = pair
    blk = interaction_block(mini_cfg, geom, pm, misregistration=WP, m2c=p2c)
    np.testing.assert_allclose(ms.model, blk.modal, rtol=0, atol=1e-12)
    assert ms.model.shape == (geom.n_slopes, p2c.shape[1])
    assert ms.sensitivity.shape == (geom.n_slopes * p2c.shape[1], len(NAMES))
    np.testing.assert_array_equal(vec(ms.model)[: geom.n_slopes], ms.model[:, 0])


def test_sigma_matches_a_direct_finite_difference(mini_cfg, pair):
    """Central differences with a 5× larger step agree to 1e-4 (measured ≤ 1.1e-5: O(δ²))."""
    geom, pm, p2c, ms = pair
    st = default_steps(pm)
    for k, name in enumerate(NAMES):
        f = FIELD[name]
        h = 5 * st[f]
        v = getattr(WP, f)
        plus = model_matrix(mini_cfg, geom, pm, p2c, WP.with_(**{f: v + h}))
        minus = model_matrix(mini_cfg, geom, pm, p2c, WP.with_(**{f: v - h}))
        direct = vec(plus - minus) / (2 * h)
        err = np.linalg.norm(ms.sensitivity[:, k] - direct) / np.linalg.norm(direct)
        assert err < 1e-4, (name, err)


def test_equivalent_to_the_zonal_sensitivities(mini_cfg, pair):
    geom, pm, p2c, ms = pair
    zonal = misregistration_sensitivities(mini_cfg, geom, pm, misregistration=WP)
    for k, name in enumerate(NAMES):
        np.testing.assert_allclose(
            ms.sensitivity[:, k], vec(np.asarray(zonal[FIELD[name]] @ p2c)), rtol=1e-9, atol=1e-9
        )


def test_linear_for_small_steps(mini_cfg, pair):
    """A step of ~0.01 pitch (DM2 pitch 1.6 m) is predicted to 2 % of the change (measured
    0.9 %; 1.8 % at twice the step: the error is the quadratic term)."""
    geom, pm, p2c, ms = pair
    delta = np.array([0.01 * 1.6, -0.005 * 1.6, 0.01 * 1.6 / 6.5, 0.005 * 1.6 / 6.5])
    moved = WP.with_(
        shift_x_m=WP.shift_x_m + delta[0],
        shift_y_m=WP.shift_y_m + delta[1],
        rotation_rad=WP.rotation_rad + delta[2],
        magnification=WP.magnification + delta[3],
    )
    actual = model_matrix(mini_cfg, geom, pm, p2c, moved)
    change = actual - ms.model
    err = np.linalg.norm(ms.predict(delta) - actual) / np.linalg.norm(change)
    assert err < 0.02, err


def test_gain_free_is_orthogonal_to_each_model_column(pair):
    geom, _, p2c, ms = pair
    s = ms.gain_free().reshape(p2c.shape[1], geom.n_slopes, len(NAMES))
    for j in range(p2c.shape[1]):
        d = ms.model[:, j]
        assert np.abs(d @ s[j]).max() <= 1e-10 * np.linalg.norm(d) * np.abs(s[j]).max()
    # what is removed is only the part along the model columns
    raw = ms.sensitivity.reshape(p2c.shape[1], geom.n_slopes, len(NAMES))
    assert np.linalg.norm(s) < np.linalg.norm(raw)


def test_layers_and_bad_parameters_refused(mini_cfg, pair):
    geom, _, p2c, _ = pair
    layer = plane_models(mini_cfg)["L1"]
    with pytest.raises(ValueError, match="layer"):
        meta_sensitivity(mini_cfg, geom, layer, np.eye(layer.n_actuators)[:, :3])
    pm = plane_models(mini_cfg)["DM2"]
    with pytest.raises(ValueError, match="unknown"):
        meta_sensitivity(mini_cfg, geom, pm, p2c, None, ("tilt",))
