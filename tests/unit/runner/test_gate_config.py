"""The configuration's ``validation`` section reaches the gate: thresholds, run length and
the runner's true DM placement (no store needed here; the closed-loop path is in
``tests/integration/test_gate_config.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import parse_config
from morfeo_calib.runner.gate import (
    GateThresholds,
    dm_interaction_mismatch,
    runner_misregistration,
    runner_options,
    true_dm_misregistration,
)
from morfeo_calib.runner.loop import ControllerSpec, LoopProducts
from morfeo_calib.runner.physical_model import RunnerOptions
from morfeo_calib.runner.propagation import Misregistration
from tests.conftest import MINI, mutated_yaml


def _cfg(mutate):
    return parse_config(mutated_yaml(MINI, mutate), "mini.yaml")


def test_defaults_of_the_dataclass_are_the_config_defaults(mini_cfg):
    assert "validation" not in MINI.read_text()
    assert GateThresholds.from_config(mini_cfg) == GateThresholds()


def test_config_thresholds_reach_from_config():
    cfg = _cfg(
        lambda d: d.update(
            validation={
                "steps": 250,
                "settle_frames": 50,
                "max_field_residual_ratio": 0.5,
                "min_field_strehl": 0.1,
                "max_command_growth": 1.5,
                "max_residual_growth": 1.25,
                "max_dm_interaction_mismatch": 0.04,
            }
        )
    )
    assert GateThresholds.from_config(cfg) == GateThresholds(
        max_field_residual_ratio=0.5,
        min_field_strehl=0.1,
        max_command_growth=1.5,
        max_residual_growth=1.25,
        max_dm_interaction_mismatch=0.04,
        steps=250,
        settle_frames=50,
    )


def test_dm_misregistration_converts_degrees_to_radians():
    cfg = _cfg(
        lambda d: d.update(
            validation={
                "true_dm_misregistration": {
                    "DM2": {
                        "shift_x_m": 0.1,
                        "shift_y_m": -0.2,
                        "rotation_deg": 1.5,
                        "magnification": 0.01,
                        "anamorphosis_0": -0.02,
                        "anamorphosis_45": 0.03,
                    }
                }
            }
        )
    )
    m = runner_misregistration(cfg.validation.true_dm_misregistration["DM2"])
    assert m == Misregistration(0.1, -0.2, math.radians(1.5), 0.01, -0.02, 0.03)
    assert m.rotation_rad == pytest.approx(0.026179938779914945, rel=1e-15)


def test_true_placement_named_dms_else_their_own_misregistration():
    def mutate(d):
        d["dms"][0]["misregistration"] = {"shift_x_m": 0.05}  # M4: calibrated
        d["dms"][1]["misregistration"] = {"rotation_deg": 2.0}  # DM2: overridden below
        d["validation"] = {"true_dm_misregistration": {"DM2": {"shift_y_m": 0.4}}}

    cfg = _cfg(mutate)
    true = true_dm_misregistration(cfg)
    assert true == {"M4": Misregistration(shift_x_m=0.05), "DM2": Misregistration(shift_y_m=0.4)}
    # DM1 is nominal: left out (the runner's default placement).
    assert "DM1" not in true


def test_explicit_options_win_dm_by_dm():
    cfg = _cfg(
        lambda d: d.update(
            validation={
                "true_dm_misregistration": {"M4": {"shift_x_m": 0.4}, "DM1": {"shift_y_m": 0.3}}
            }
        )
    )
    assert runner_options(cfg).dm_misregistration == {
        "M4": Misregistration(shift_x_m=0.4),
        "DM1": Misregistration(shift_y_m=0.3),
    }
    base = RunnerOptions(noise=False, dm_misregistration={"M4": Misregistration()})
    opt = runner_options(cfg, base)
    assert opt.noise is False
    assert opt.dm_misregistration == {
        "M4": Misregistration(),
        "DM1": Misregistration(shift_y_m=0.3),
    }
    assert runner_options(parse_config(MINI.read_text())).dm_misregistration == {}


def test_dm_interaction_mismatch_needs_the_products_d_dm(mini_cfg):
    spec = ControllerSpec(np.ones(1), np.ones(1), 1.0, np.ones(1), 500.0)
    products = LoopProducts(mc=np.zeros((1, 1)), m2c={}, ho=spec)  # no D_DM
    with pytest.raises(ValueError, match="D_DM"):
        dm_interaction_mismatch(mini_cfg, None, products)
