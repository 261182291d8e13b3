"""Issue 20: strict types and bounded inputs in the configuration — every bad input a
clear exit-2 problem naming the field and the bound, in bounded memory and time."""

from __future__ import annotations

import tracemalloc

import pytest

from morfeo_calib.config.loader import (
    MAX_CONFIG_BYTES,
    MAX_YAML_NODES,
    load_config,
    parse_config,
)
from morfeo_calib.config.validators import MAX_GRID_SIDE
from morfeo_calib.errors import ConfigError
from tests.conftest import MINI

MINI_TEXT = MINI.read_text()


def _problems(text: str) -> list:
    with pytest.raises(ConfigError) as ei:
        parse_config(text, "t.yaml")
    assert ei.value.exit_code == 2
    return ei.value.problems


def _one(text: str):
    probs = _problems(text)
    assert len(probs) == 1, [p.format() for p in probs]
    return probs[0]


def _sub(old: str, new: str) -> str:
    assert MINI_TEXT.count(old) >= 1, old
    return MINI_TEXT.replace(old, new, 1)


def _first_wfs_line() -> str:
    return next(ln for ln in MINI_TEXT.splitlines() if "n_subap:" in ln)


@pytest.mark.parametrize("value", ["true", '"10"', "10.0", "'8'"])
def test_n_subap_must_be_an_integer_not_a_coerced_value(value):
    line = _first_wfs_line()
    import re

    new = re.sub(r"n_subap: *\d+", f"n_subap: {value}", line)
    p = _one(MINI_TEXT.replace(line, new, 1))
    assert p.path.endswith("n_subap") and "integer" in p.message


def test_a_quoted_number_is_not_a_float():
    p = _one(_sub("seeing_arcsec: 0.65", 'seeing_arcsec: "0.65"'))
    assert p.path == "atmosphere.seeing_arcsec" and "number" in p.message


def test_exponent_notation_without_a_dot_or_sign_is_a_number():
    cfg = parse_config(_sub("seeing_arcsec: 0.65", "seeing_arcsec: 65e-2"))
    assert cfg.atmosphere.seeing_arcsec == pytest.approx(0.65)


def test_yaml_alias_bomb_is_refused_quickly():
    lines = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for i in range(1, 12):
        prev = f"*a{i - 1}"
        lines.append(f"a{i}: &a{i} [{', '.join([prev] * 10)}]")
    bomb = "\n".join(lines) + "\n"
    assert len(bomb) < 2048
    tracemalloc.start()
    try:
        p = _one(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "YAML nodes" in p.message and str(MAX_YAML_NODES) in p.message
    assert peak < 50 * 2**20


def test_dev_zero_and_huge_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match=f"larger than {MAX_CONFIG_BYTES} bytes"):
        load_config("/dev/zero")
    big = tmp_path / "big.yaml"
    big.write_text("# " + "x" * MAX_CONFIG_BYTES + "\n")
    with pytest.raises(ConfigError, match="larger than"):
        load_config(big)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path)  # a directory


def test_deeply_nested_document_is_refused():
    p = _one("a: " + "[" * 5000 + "]" * 5000 + "\n")
    assert "nested" in p.message or "YAML" in p.message


@pytest.mark.parametrize("pitch", [2e-3, 1e-3, 1e-4])
def test_fine_dm_pitch_is_refused_with_bounded_memory(pitch):
    """Validation allocated O((meta-pupil/pitch)²): 3.5 GB at 1e-3 m, MemoryError at
    1e-4 m. The grid size is now checked from the numbers alone."""
    text = _sub(
        "{name: M4,  conjugation_m: 600,   pitch_m: 0.8",
        f"{{name: M4,  conjugation_m: 600,   pitch_m: {pitch}",
    )
    tracemalloc.start()
    try:
        probs = _problems(text)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    [p] = [p for p in probs if p.path == "dms[0].pitch_m"]
    assert f"bound of {MAX_GRID_SIDE} per side" in p.message
    assert peak < 64 * 2**20, peak


def test_fine_layer_pitch_is_refused():
    text = _sub(
        "{distance_m: 0,     n_modes: 60, first_mode: 5, pitch_m: 0.8}",
        "{distance_m: 0,     n_modes: 60, first_mode: 5, pitch_m: 0.0001}",
    )
    assert any(p.path == "reconstruction[0].pitch_m" for p in _problems(text))


@pytest.mark.parametrize("steps", [0, -1, 10**12])
def test_validation_steps_are_bounded(steps):
    assert "\nvalidation:" not in MINI_TEXT
    p = _one(MINI_TEXT + f"validation:\n  steps: {steps}\n")
    assert p.path == "validation.steps" and ("20" in p.message or "1000000" in p.message)
