"""Issue 20: a fuzz test over the configuration model. Each example is mini.yaml with one
field replaced by a hostile value (wrong type, NaN, huge, empty, nested, missing,
unknown key). Every example either validates or raises ConfigError (exit 2) whose
problems name a field path — never another exception — and the whole run stays within a
memory bound (peak RSS growth, so every example is bounded; no wall-clock threshold).
"""

from __future__ import annotations

import copy
import resource
import sys

import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from morfeo_calib.config.loader import parse_config  # noqa: E402
from morfeo_calib.config.models import SystemConfig  # noqa: E402
from morfeo_calib.errors import ConfigError  # noqa: E402
from tests.conftest import MINI  # noqa: E402

BASE = yaml.safe_load(MINI.read_text())
N_EXAMPLES = 500
RSS_BOUND_BYTES = 1 << 30


def _paths(node, prefix=()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


PATHS = _paths(BASE)

hostile_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1, 2**31, 10**9, 10**12]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e-300, 1e300, -0.0, 1e-4, 1e-9]),
    st.text(max_size=20),
    st.sampled_from(["10", "true", "nan", "", "M4", "lgs", "integrator", "K"]),
)
hostile = st.recursive(
    hostile_scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


@st.composite
def mutated(draw) -> tuple[dict, tuple]:
    doc = copy.deepcopy(BASE)
    path = draw(st.sampled_from(PATHS))
    parent = doc
    for part in path[:-1]:
        parent = parent[part]
    action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "unknown"]))
    if action == "delete" and isinstance(parent, dict):
        del parent[path[-1]]
    elif action == "unknown" and isinstance(parent, dict):
        parent[draw(st.text(min_size=1, max_size=10))] = draw(hostile_scalars)
    else:
        parent[path[-1]] = draw(hostile)
    return doc, path


def _maxrss_bytes() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024


@pytest.fixture(scope="module")
def rss_start():
    start = _maxrss_bytes()
    yield start
    grown = _maxrss_bytes() - start
    assert grown <= RSS_BOUND_BYTES, f"validation grew the peak RSS by {grown / 2**20:.0f} MiB"


@settings(
    max_examples=N_EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(case=mutated())
def test_hostile_configurations_are_refused_naming_the_field(rss_start, case):
    doc, path = case
    try:
        text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    except yaml.YAMLError:
        return
    try:
        cfg = parse_config(text, "fuzz.yaml")
    except ConfigError as exc:
        assert exc.exit_code == 2
        assert exc.problems
        for p in exc.problems:
            assert isinstance(p.loc, tuple) and p.message
            p.format("fuzz.yaml")  # renders
        assert any(p.loc for p in exc.problems) or "YAML" in str(exc), str(exc)
        return
    assert isinstance(cfg, SystemConfig)


def test_fuzz_budget_is_the_issue_s():
    assert N_EXAMPLES >= 500 and RSS_BOUND_BYTES <= 1 << 30


# --- Issue 30: the YAML text itself, mutated --------------------------------------------
# mini.yaml's own text with one node rewritten: a tag, a scalar YAML 1.1 and 1.2 read
# differently, a non-string key, an anchor and its alias, a merge key, deep nesting,
# arbitrary unicode. Each edit is made at the node's span in the text (so the document
# keeps its block and flow layout), and its YAML path and line are known: an edit the
# loader must refuse is refused *at that path and line*; any other edit either validates
# or is refused with a ConfigError naming a field (or malformed YAML, with its line).

TEXT = MINI.read_text()


def _spans(node, path=(), out=None) -> dict:
    """{"value": [(path, node)], "key": [(path, key_node)], "map": [(path, node)]}."""
    out = {"value": [], "key": [], "map": []} if out is None else out
    if isinstance(node, yaml.MappingNode):
        out["map"].append((path, node))
        for k, v in node.value:
            out["key"].append(((*path, k.value), k))
            _spans(v, (*path, k.value), out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _spans(v, (*path, i), out)
    else:
        out["value"].append((path, node))
    return out


SPANS = _spans(yaml.compose(TEXT))

#: Values the loader must refuse where they stand (tags, YAML 1.1/1.2 ambiguities, lone
#: surrogates, integers past the digit bound).
REFUSED_VALUES = [
    "!!python/object/apply:os.system ['true']",
    "!!python/name:os.system",
    "!!binary aGVsbG8=",
    "!!set {a: null}",
    "!!omap [{a: 1}]",
    "!!pairs [{a: 1}]",
    "!!timestamp 2001-12-14",
    "!foo 1",
    "!<tag:example.com,2000:x> 1",
    "!!int abc",
    "!!float x",
    "!!bool maybe",
    "!!null abc",
    "!!str 12",
    "!!int '5'",
    "!!map 1",
    "!!seq x",
    "1:30",
    "-1:30:00",
    "190:20:30.15",
    "0777",
    "010",
    "089",
    "0o17",
    "0b101",
    "+0x1F",
    "1_000",
    "1_0.5",
    "0_6",
    "yes",
    "No",
    "on",
    "OFF",
    '"\\ud800"',
    '"a\\udfffb"',
    "9" * 101,
]
#: Mapping keys the loader must refuse.
REFUSED_KEYS = [
    "1", "-3", "0x10", "1.5", "1e3", "~", "null", "true", "False", ".inf", "yes", "1:30",
    "010", "[a, b]", "{a: 1}", "!!int 7", "!!str 7", "!foo x", '"\\udc80"',
]  # fmt: skip
#: Edits with no fixed outcome (valid, or refused somewhere).
ODD_VALUES = [
    "0x50", "0x0", "+12", "-0", "00", "1.", ".5", "1e3", "1E-3", "-.inf", ".NaN", "~", "",
    "null", "True", "'quoted'", '"1:30"', "'010'", "2026-12-18", "=", "<<", "y", "n",
    "é", "💥", "'日本語'", '"\\u00e9"', '"\\x00"', "[]", "{}", "[1, [2, [3]]]",
    "*undefined", "&a 3", "{1: 2}", "{a: {b: {c: 1}}}", "1e400", "-1e400", "1" * 99,
]  # fmt: skip

unicode_text = st.one_of(
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12),
    st.text(max_size=6),
)


def _two(draw, spans: list) -> list:
    """Two distinct entries of ``spans``, in document order."""
    pair = draw(st.lists(st.sampled_from(spans), min_size=2, max_size=2, unique_by=lambda x: x[0]))
    return sorted(pair, key=lambda x: x[1].start_mark.index)


def _quoted(s: str) -> str:
    import json

    return json.dumps(s)  # a JSON string is a YAML double-quoted scalar


@st.composite
def text_edit(draw) -> tuple[str, str, tuple, int]:
    """(text, kind, path, line): kind "value" / "key" (must be refused at path, line) or
    "any" (no fixed outcome)."""
    kind = draw(st.sampled_from(["value", "key", "odd", "nest", "unicode", "alias", "merge"]))
    if kind in ("value", "odd", "nest", "unicode"):
        path, node = draw(st.sampled_from(SPANS["value"]))
        if kind == "value":
            new = draw(st.sampled_from(REFUSED_VALUES))
        elif kind == "odd":
            new = draw(st.sampled_from(ODD_VALUES))
        elif kind == "nest":
            depth = draw(st.integers(1, 600))  # past the recursion limit from ~300
            opener = draw(st.sampled_from(["[", "{a: "]))
            close = "]" if opener == "[" else "}"
            new = opener * depth + "1" + close * depth
        else:
            raw = draw(unicode_text)
            new = _quoted(raw) if draw(st.booleans()) else raw
        i, j = node.start_mark.index, node.end_mark.index
        text = TEXT[:i] + new + TEXT[j:]
        return text, "value" if kind == "value" else "any", path, node.start_mark.line + 1
    if kind == "key":
        path, node = draw(st.sampled_from(SPANS["key"]))
        new = draw(st.sampled_from(REFUSED_KEYS))
        i, j = node.start_mark.index, node.end_mark.index
        return TEXT[:i] + new + TEXT[j:], "key", path[:-1], node.start_mark.line + 1
    if kind == "alias":
        (_, n1), (p2, n2) = _two(draw, SPANS["value"])
        a, (b, c) = n1.start_mark.index, (n2.start_mark.index, n2.end_mark.index)
        text = TEXT[:a] + "&x " + TEXT[a:b] + "*x" + TEXT[c:]
        return text, "any", p2, n2.start_mark.line + 1
    (_, m1), (p2, m2) = _two(draw, SPANS["map"][1:])  # m2 may lie inside m1: a cycle
    a, b = m1.start_mark.index, m2.start_mark.index
    if m2.flow_style:
        merge = "{<<: *m, " + TEXT[b + 1 :]
    else:
        merge = "<<: *m\n" + " " * m2.start_mark.column + TEXT[b:]
    anchor = "&m " if m1.flow_style else "&m\n" + " " * m1.start_mark.column
    return TEXT[:a] + anchor + TEXT[a:b] + merge, "any", p2, m2.start_mark.line + 1


def _check_refusal(exc: ConfigError) -> None:
    assert exc.exit_code == 2
    assert exc.problems
    for p in exc.problems:
        assert isinstance(p.loc, tuple) and p.message
        p.format("fuzz.yaml").encode("utf-8")  # printable on a UTF-8 terminal
    assert any(p.loc for p in exc.problems) or any(
        "YAML" in p.message and p.line for p in exc.problems
    ) or "nested too deeply" in str(exc), str(exc)  # fmt: skip


@settings(
    max_examples=N_EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(case=text_edit())
def test_mutated_yaml_text_is_read_strictly_or_refused_naming_the_field(rss_start, case):
    text, kind, path, line = case
    if kind != "any":
        try:
            yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.YAMLError:  # the edit broke the YAML itself (e.g. a flow indicator)
            kind = "malformed"
    try:
        cfg = parse_config(text, "fuzz.yaml")
    except ConfigError as exc:
        _check_refusal(exc)
        if kind == "malformed":
            assert [p.message.startswith("malformed YAML") and p.line for p in exc.problems]
            assert all(p.message.startswith("malformed YAML") for p in exc.problems)
        elif kind == "value":
            assert any(p.loc == path and p.line == line for p in exc.problems), str(exc)
        elif kind == "key":
            at = [p for p in exc.problems if p.loc[: len(path)] == path and p.line == line]
            assert at, str(exc)
        return
    assert kind == "any", f"{kind} edit at {path} (line {line}) was accepted"
    assert isinstance(cfg, SystemConfig)


@pytest.mark.parametrize("value", ["0x50", "80"])
def test_unambiguous_integers_are_read(value):
    cfg = parse_config(TEXT.replace("pupil_samples: 80", f"pupil_samples: {value}"))
    assert cfg.telescope.pupil_samples == 80


def test_an_anchor_merged_into_a_sibling_reads_as_written_out():
    """``<<: *w`` is YAML's merge: the merged entry equals the one written in full."""
    lines = TEXT.splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if ln.startswith("  - {name: LGSWFS1,"))
    fourth = next(i for i, ln in enumerate(lines) if ln.startswith("  - {name: LGSWFS4,"))
    lines[first] = lines[first].replace("  - {", "  - &w {", 1)
    # LGSWFS4 differs from LGSWFS1 in its name, source and lenslet rotation only
    lines[fourth : fourth + 3] = [
        "  - {<<: *w, name: LGSWFS4, source: LGS4, lenslet_rotation_deg: 6.2}\n"
    ]
    assert parse_config("".join(lines)) == parse_config(TEXT)
