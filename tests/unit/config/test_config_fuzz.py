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
