"""Issue 30: the configuration's YAML is read strictly — a document means the same to
PyYAML (YAML 1.1) and to YAML 1.2 tools, or it is refused at the offending node with
exit 2, naming the field and its line; no tag builds anything but a core value."""

from __future__ import annotations

import math

import pytest

from morfeo_calib.config.loader import parse_config
from morfeo_calib.config.yaml_checks import yaml12_value
from morfeo_calib.errors import ConfigError
from tests.conftest import MINI

TEXT = MINI.read_text()
LINE = next(i for i, ln in enumerate(TEXT.splitlines(), 1) if "seeing_arcsec:" in ln)


def _refused(old: str, new: str):
    assert old in TEXT
    with pytest.raises(ConfigError) as ei:
        parse_config(TEXT.replace(old, new, 1), "t.yaml")
    assert ei.value.exit_code == 2
    return ei.value.problems


@pytest.mark.parametrize(
    "value",
    [
        "!!python/object/apply:os.system ['true']",  # would run a command in yaml.unsafe_load
        "!!binary MC42NQ==",
        "!!timestamp 2001-12-14",
        "!!set {a: null}",
        "!foo 0.65",
        "!!str 0.65",  # explicit core tag changing the reading
        "!!int abc",  # PyYAML's int constructor would raise ValueError
        "!!bool maybe",  # ... KeyError
        "!!map 0.65",  # ... ValueError
        "1:30",  # sexagesimal: 90 in YAML 1.1, a string in 1.2
        "0:39",
        "010",  # 8 in YAML 1.1, 10 in 1.2
        "089",  # a string in YAML 1.1, 89 in 1.2
        "0o10",
        "0b10",
        "1_0",
        "+0x1F",
        "yes",
        "off",
        '"\\ud800"',
    ],
)
def test_a_tag_or_an_ambiguous_scalar_is_refused_at_its_field(value):
    probs = _refused("seeing_arcsec: 0.65", f"seeing_arcsec: {value}")
    assert [(p.path, p.line) for p in probs] == [("atmosphere.seeing_arcsec", LINE)]


@pytest.mark.parametrize("key", ["1", "1.5", "~", "true", "yes", "010", "[a, b]", "!!int 3"])
def test_a_key_that_is_not_a_string_is_refused(key):
    probs = _refused("  seeing_arcsec: 0.65", f"  {key}: 1\n  seeing_arcsec: 0.65")
    assert len(probs) == 1 and probs[0].path.startswith("atmosphere") and probs[0].line == LINE
    assert "key" in probs[0].message or "tag" in probs[0].message or "ambiguous" in probs[0].message


@pytest.mark.parametrize(
    "doc, where",
    [("a: &x [1, *x]\n", "a[1]"), ("a: &x {b: *x}\n", "a.b"), ("a: &x {<<: *x}\n", "a")],
)
def test_a_document_that_contains_itself_is_refused(doc, where):
    with pytest.raises(ConfigError) as ei:
        parse_config(doc)
    assert [p.path for p in ei.value.problems] == [where]


def test_nesting_that_pyyaml_composes_is_bounded_before_it_is_walked():
    probs = _refused("seeing_arcsec: 0.65", "seeing_arcsec: " + "[" * 200 + "]" * 200)
    assert len(probs) == 1 and "nested" in probs[0].message
    assert probs[0].path.startswith("atmosphere.seeing_arcsec")


def test_a_control_character_is_refused_with_its_line():
    probs = _refused("seeing_arcsec: 0.65", "seeing_arcsec: \x1f")
    assert probs[0].line == LINE and "U+001F" in probs[0].message


@pytest.mark.parametrize("value", ["0x41", "65", "6.5e1", "65.0"])
def test_numbers_both_versions_read_alike_are_read(value):
    cfg = parse_config(TEXT.replace("outer_scale_m: 25.0", f"outer_scale_m: {value}", 1))
    assert cfg.atmosphere.outer_scale_m == 65


def test_dates_and_equals_signs_are_strings_as_in_yaml_1_2():
    cfg = parse_config(TEXT.replace("name: mini", "name: 2026-12-18", 1))
    assert cfg.name == "2026-12-18"
    assert parse_config(TEXT.replace("name: mini", "name: =", 1)).name == "="


@pytest.mark.parametrize(
    "text, value",
    [
        ("010", 10), ("0o10", 8), ("0x10", 16), ("1:30", "1:30"), ("1_000", "1_000"),
        ("yes", "yes"), ("True", True), ("~", None), ("", None), ("1e3", 1000.0),
        ("-.inf", -math.inf), ("+12", 12), ("1.", 1.0),
    ],
)  # fmt: skip
def test_the_yaml_1_2_reading_follows_the_core_schema(text, value):
    """YAML 1.2.2, section 10.3.2 (the core schema's resolution table)."""
    got = yaml12_value(text)
    assert type(got) is type(value) and got == value
