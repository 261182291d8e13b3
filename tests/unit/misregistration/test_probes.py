"""Probe-mode choice and M2C selection (modes: Noll-like 1-based indices)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.misregistration.estimator import column_correlations
from morfeo_calib.misregistration.probes import (
    automatic_probe_modes,
    probe_m2c,
    probe_modes,
)
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration


def _with_probes(cfg, modes):
    mis = cfg.misregistration.model_copy(update={"probe_modes": modes})
    return cfg.model_copy(update={"misregistration": mis})


def test_automatic_choice_on_mini(mini_cfg):
    # radial orders ≤ ⌊(metapupil / pitch) / 2⌋: M4 8.47/0.8 → 5, DM2 13.0/1.6 → 4, DM1 21.6/2.4 → 4
    assert probe_modes(mini_cfg, "M4") == tuple(range(2, 22))
    assert probe_modes(mini_cfg, "DM2") == tuple(range(5, 16))
    assert probe_modes(mini_cfg, "DM1") == tuple(range(2, 16))
    assert automatic_probe_modes(mini_cfg, "M4") == probe_modes(mini_cfg, "M4")


def test_configured_probes(mini_cfg):
    cfg = _with_probes(mini_cfg, {"M4": (3, 5, 8), "DM1": (2, 4)})
    assert probe_modes(cfg, "M4") == (3, 5, 8)
    assert probe_modes(cfg, "DM1") == (2, 4)
    assert probe_modes(cfg, "DM2") == automatic_probe_modes(mini_cfg, "DM2")  # not named
    bad = _with_probes(mini_cfg, {"DM2": (3, 5, 8)})  # (built unvalidated: the check here)
    with pytest.raises(ValueError, match="not controlled modes of DM2"):
        probe_modes(bad, "DM2")  # DM2 controls modes 5…44
    with pytest.raises(KeyError):
        probe_modes(mini_cfg, "L1")


def test_probe_m2c_selects_columns(mini_cfg):
    basis = modal_basis(mini_cfg, plane_models(mini_cfg)["DM2"])
    p = probe_m2c(mini_cfg, "DM2", basis, (5, 9, 44))
    np.testing.assert_array_equal(p, basis.m2c[:, [0, 4, 39]])
    with pytest.raises(ValueError, match="outside the basis"):
        probe_m2c(mini_cfg, "DM2", basis, (4,))
    with pytest.raises(ValueError, match="basis of"):
        probe_m2c(mini_cfg, "M4", basis, (5,))
    with pytest.raises(ValueError, match="repeated"):
        probe_m2c(mini_cfg, "DM2", basis, (5, 5))


def test_automatic_probes_keep_their_shape_after_a_large_shift(mini_cfg):
    """Why the low orders: after a 0.8-pitch shift of M4 (0.64 m) every automatic probe's
    LGSWFS1 response still correlates ≥ 0.6 with the unshifted model, while the highest
    modes (≥ 55) have lost it (mean ≤ 0.25) — they would not capture such a shift."""
    pm = plane_models(mini_cfg)["M4"]
    basis = modal_basis(mini_cfg, pm)
    geom = wfs_geometry(mini_cfg, "LGSWFS1", 30.0)
    z0 = interaction_block(mini_cfg, geom, pm).zonal
    z1 = interaction_block(
        mini_cfg, geom, pm, misregistration=Misregistration(shift_x_m=0.64)
    ).zonal
    low = probe_m2c(mini_cfg, "M4", basis, probe_modes(mini_cfg, "M4"))
    high = probe_m2c(mini_cfg, "M4", basis, tuple(range(55, 72)))
    c_low = column_correlations(np.asarray(z1 @ low), np.asarray(z0 @ low))
    c_high = column_correlations(np.asarray(z1 @ high), np.asarray(z0 @ high))
    assert c_low.min() >= 0.6, c_low
    assert c_high.mean() <= 0.25, c_high
