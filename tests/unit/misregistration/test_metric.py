"""Displacement metric (units: pitch of the DM; shifts in m, rotation in rad)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.misregistration.metric import displacement_pitch, dm_frame, step_pitch
from morfeo_calib.optics.misregistration import Misregistration


def test_identity_and_shift(mini_cfg):
    zero = Misregistration()
    assert displacement_pitch(mini_cfg, "M4", zero, zero) == 0.0
    # a shift of s metres is s / pitch, whatever the actuators
    assert displacement_pitch(mini_cfg, "M4", Misregistration(shift_x_m=0.4), zero) == (
        pytest.approx(0.5, rel=1e-12)
    )
    d = displacement_pitch(mini_cfg, "DM2", Misregistration(shift_x_m=0.3, shift_y_m=-0.4), zero)
    assert d == pytest.approx(0.5 / 1.6, rel=1e-12)


def test_rotation_and_magnification_use_actuators_inside_the_metapupil(mini_cfg):
    fr = dm_frame(mini_cfg, "M4")
    r = np.hypot(*fr.actuators.T)
    # M4 has 100 actuators, 88 inside its 8.47 m meta-pupil (outermost inside at 4.08 m)
    assert len(fr.actuators) == 88 and r.max() == pytest.approx(4.0792, abs=1e-4)
    zero = Misregistration()
    rho = math.radians(1.0)
    d = displacement_pitch(mini_cfg, "M4", Misregistration(rotation_rad=rho), zero)
    assert d == pytest.approx(2 * math.sin(rho / 2) * r.max() / 0.8, rel=1e-12)
    d = displacement_pitch(mini_cfg, "M4", Misregistration(magnification=0.02), zero)
    assert d == pytest.approx(0.02 * r.max() / 0.8, rel=1e-12)


def test_symmetric_and_step_version(mini_cfg):
    a = Misregistration(shift_x_m=0.1, rotation_rad=0.01, magnification=0.01)
    b = Misregistration(shift_y_m=-0.2, magnification=-0.005)
    assert displacement_pitch(mini_cfg, "DM1", a, b) == pytest.approx(
        displacement_pitch(mini_cfg, "DM1", b, a), rel=1e-12
    )
    names = ("shift_x", "rotation")
    step = (0.05, -0.002)
    moved = a.with_(shift_x_m=a.shift_x_m + 0.05, rotation_rad=a.rotation_rad - 0.002)
    assert step_pitch(mini_cfg, "DM1", a, names, step) == pytest.approx(
        displacement_pitch(mini_cfg, "DM1", moved, a), rel=1e-12
    )


def test_unknown_dm(mini_cfg):
    with pytest.raises(KeyError):
        displacement_pitch(mini_cfg, "L0", Misregistration(), Misregistration())
    with pytest.raises(KeyError):
        dm_frame(mini_cfg, "M5")
