"""Config hook: loops whose ‖S‖∞ ≥ 2 are refused unless explicitly allowed."""

from __future__ import annotations

import time

import pytest

from morfeo_calib.config import load_config, parse_config
from morfeo_calib.config.validators import _loops as loop_checks
from morfeo_calib.control.adapters import analyze_loop
from morfeo_calib.errors import ConfigError
from tests.conftest import MINI, MORFEO, mutated_yaml


def _edit_loops(**edits):
    def mutate(d):
        loops = d.setdefault("loops", {})
        for key, value in edits.items():
            loops[key] = value

    return mutate


HO_BAD = {
    "rate_hz": 500,
    "delay_frames": 3,
    "law": "polc",
    "controller": {"kind": "integrator", "gain": 0.5},
}
LO_BAD_FOCUS = {
    "rate_hz": 500,
    "delay_frames": 2,
    "controller": {"kind": "iir", "gain": 0.4},
    "focus_controller": {"kind": "integrator", "gain": 1.2},
}
LO_BAD_TT = {
    "rate_hz": 500,
    "delay_frames": 3,
    "controller": {"kind": "iir", "gain": 0.6},
    "focus_controller": {"kind": "integrator", "gain": 0.2},
}


@pytest.mark.parametrize("path", [MINI, MORFEO])
def test_shipped_configurations_pass(path):
    load_config(path)


def test_ho_violation_is_refused_with_the_numbers():
    with pytest.raises(ConfigError) as exc:
        parse_config(mutated_yaml(MINI, _edit_loops(ho=HO_BAD)), "mini.yaml")
    (p,) = exc.value.problems
    assert p.loc == ("loops", "ho", "controller", "gain")
    assert p.value == 0.5
    assert "‖S‖∞ = 6.031" in p.message  # integrator g = 0.5, 3 frames
    assert "(0, 0.2775)" in p.message  # gains meeting ‖S‖∞ < 2
    assert "allow_sensitivity_violation" in p.message


def test_lo_focus_unstable_and_tip_tilt_violations():
    with pytest.raises(ConfigError) as exc:
        parse_config(mutated_yaml(MINI, _edit_loops(lo=LO_BAD_FOCUS)), "mini.yaml")
    (p,) = exc.value.problems
    assert p.loc == ("loops", "lo", "focus_controller", "gain")
    assert "unstable" in p.message and "(0, 0.4538)" in p.message
    with pytest.raises(ConfigError) as exc:
        parse_config(mutated_yaml(MINI, _edit_loops(lo=LO_BAD_TT)), "mini.yaml")
    (p,) = exc.value.problems
    assert p.loc == ("loops", "lo", "controller", "gain")
    # mini's LO WFSs run at 500/500/250 Hz: the runner closes the seed IIR inside the
    # multirate complementary filter (g_track = 0.02), which no IIR gain makes robust
    # with 3 frames of delay (the IIR alone would: (0.1738, 0.4613)).
    assert "‖S‖∞ = 2.782" in p.message and "gains meeting it: none" in p.message
    assert "loops.lo.tracking_gain = 0.02" in p.message
    # with a slower offset tracking (g_track = 0.01) a band of IIR gains meets it again
    lo_ok = {**LO_BAD_TT, "tracking_gain": 0.01}
    with pytest.raises(ConfigError) as exc:
        parse_config(mutated_yaml(MINI, _edit_loops(lo=lo_ok)), "mini.yaml")
    (p,) = exc.value.problems
    assert "(0.2612, 0.4377)" in p.message


def test_violation_accepted_when_allowed():
    cfg = parse_config(
        mutated_yaml(
            MINI, _edit_loops(ho=HO_BAD, lo=LO_BAD_FOCUS, allow_sensitivity_violation=True)
        ),
        "mini.yaml",
    )
    assert cfg.loops.allow_sensitivity_violation is True
    assert cfg.loops.ho.controller.gain == 0.5


def test_ref_loop_is_not_checked():
    ref = {"rate_hz": 100, "delay_frames": 2, "controller": {"kind": "integrator", "gain": 0.8}}
    cfg = parse_config(mutated_yaml(MINI, _edit_loops(ref=ref)), "mini.yaml")
    # Accepted although it violates the requirement: only HO and LO are checked.
    assert analyze_loop(cfg.loops.ref).sensitivity_peak > 2


def test_the_loop_checks_are_fast(morfeo_cfg):
    """They run on every configuration load: ~2 ms for the three loops in practice."""
    assert list(loop_checks(morfeo_cfg)) == []
    t0 = time.perf_counter()
    for _ in range(10):
        list(loop_checks(morfeo_cfg))
    assert (time.perf_counter() - t0) / 10 < 0.05
