"""What a configuration's YAML may hold, checked on the composed node graph before any
value is built.

A configuration is read by PyYAML (YAML 1.1) here, and by other tools (YAML 1.2) at the
observatory: a document must mean the same to both. Refused, each as a
:class:`~morfeo_calib.errors.ConfigProblem` naming its YAML path and line:

* tags other than YAML's core ones (``!!python/...``, ``!!binary``, ``!!set``,
  ``!!timestamp``, ``!foo``), and explicit core tags that change what the text would
  read as (``!!str 5``, ``!!int abc``, ``!!map 1``);
* plain scalars that YAML 1.1 and YAML 1.2's core schema read differently: sexagesimal
  ``1:30`` (90 or a string), ``010`` (8 or 10), ``0o10``, ``0b11``, ``1_000``, ``yes`` /
  ``no`` / ``on`` / ``off`` (booleans or strings);
* integers of more than :data:`MAX_INT_DIGITS` digits, collections nested more than
  :data:`MAX_DEPTH` levels (merge keys and aliases followed);
* strings holding a lone UTF-16 surrogate (``"\\ud800"``: not a Unicode character);
* mapping keys that are not strings (``1:``, ``~:``, ``true:``, ``[a, b]:``), duplicate
  keys, and merge keys (``<<``) whose value is not a mapping or a list of mappings.
"""

from __future__ import annotations

import math
import re
from typing import Any

import yaml

from morfeo_calib.errors import ConfigProblem

_T = "tag:yaml.org,2002:"
#: Tags a scalar may carry (as written or as resolved): YAML's core scalar types.
SCALAR_TAGS = frozenset(_T + t for t in ("str", "int", "float", "bool", "null"))
#: Tag each collection kind must carry.
COLLECTION_TAGS = {yaml.SequenceNode: _T + "seq", yaml.MappingNode: _T + "map"}
_MERGE = _T + "merge"
#: Longest integer literal read [digits] (an int64 has 19; Python refuses 4300).
MAX_INT_DIGITS = 100
#: Deepest nesting of collections read (a configuration nests 4 levels; every later
#: step walks the document recursively, and PyYAML composes up to ~300 levels).
MAX_DEPTH = 32

# YAML 1.2 core schema (spec 1.2.2, section 10.3.2), the reading of every other tool.
_Y12_RULES: tuple[tuple[re.Pattern[str], str], ...] = (
    (re.compile(r"null|Null|NULL|~|"), "null"),
    (re.compile(r"true|True|TRUE|false|False|FALSE"), "bool"),
    (re.compile(r"[-+]?[0-9]+"), "int10"),
    (re.compile(r"0o[0-7]+"), "int8"),
    (re.compile(r"0x[0-9a-fA-F]+"), "int16"),
    (re.compile(r"[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"), "float"),
    (re.compile(r"[-+]?(?:\.inf|\.Inf|\.INF)"), "inf"),
    (re.compile(r"\.nan|\.NaN|\.NAN"), "nan"),
)
_SURROGATE = re.compile("[\ud800-\udfff]")


def yaml12_kind(text: str) -> str:
    """Which YAML 1.2 core-schema rule reads the plain scalar ``text``: ``null``,
    ``bool``, ``int10``, ``int8``, ``int16``, ``float``, ``inf``, ``nan`` or ``str``."""
    for rx, kind in _Y12_RULES:
        if rx.fullmatch(text):
            return kind
    return "str"


def yaml12_value(text: str) -> Any:
    """The value YAML 1.2's core schema gives the plain scalar ``text``."""
    kind = yaml12_kind(text)
    if kind == "null":
        return None
    if kind == "bool":
        return text.lower() == "true"
    if kind == "int10":
        return int(text)
    if kind in ("int8", "int16"):
        return int(text[2:], 8 if kind == "int8" else 16)
    if kind == "float":
        return float(text)
    if kind == "inf":
        return -math.inf if text.startswith("-") else math.inf
    if kind == "nan":
        return math.nan
    return text


def _same(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    return bool(a == b)


def short_tag(tag: str) -> str:
    """``tag:yaml.org,2002:int`` → ``!!int`` (other tags as written)."""
    return "!!" + tag.removeprefix(_T) if tag.startswith(_T) else tag


def _escaped(text: str) -> str:
    """``text`` with lone surrogates as ``\\udxxx`` escapes (printable, encodable)."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def scalar_problem(node: yaml.ScalarNode, loader: yaml.SafeLoader) -> str | None:
    """Why the scalar ``node`` is refused, else ``None``. ``loader`` resolves implicit
    tags and builds values as the configuration loader does."""
    if node.tag not in SCALAR_TAGS:
        return f"the YAML tag {short_tag(node.tag)} is not allowed in a configuration"
    plain = node.style is None
    implicit = loader.resolve(yaml.ScalarNode, node.value, (plain, not plain))
    if node.tag != implicit:
        return (
            f"an explicit YAML tag ({short_tag(node.tag)}) is not allowed in a "
            f"configuration: write the value itself (quote a string)"
        )
    if _SURROGATE.search(node.value):
        return "the text holds a lone UTF-16 surrogate, which is not a Unicode character"
    kind12 = yaml12_kind(node.value) if plain else "str"
    digits = sum(c.isalnum() for c in node.value)
    if (node.tag == _T + "int" or kind12.startswith("int")) and digits > MAX_INT_DIGITS:
        return f"an integer of {digits} digits, more than the bound {MAX_INT_DIGITS}"
    if plain:
        v12 = yaml12_value(node.value)
        v11 = loader.construct_object(node)
        if not _same(v11, v12):
            return (
                f"ambiguous scalar: YAML 1.1 reads it as {v11!r}, YAML 1.2 as {v12!r}; "
                "write it so that both agree (a decimal number, true or false, or a "
                "quoted string)"
            )
    return None


def node_problems(
    node: yaml.Node | None,
    loader: yaml.SafeLoader,
    loc: tuple = (),
    seen: set[int] | None = None,
    depth: int = 0,
    open_: set[int] | None = None,
) -> list[ConfigProblem]:
    """Every node of the composed document that the configuration refuses (see the
    module's docstring), with its YAML path and 1-based line. A node reached again
    through an alias is reported once; an alias inside its own anchor's collection
    (``a: &x [*x]``, a document that contains itself) is refused."""
    seen = set() if seen is None else seen
    open_ = set() if open_ is None else open_  # the collections being walked
    if node is None:
        return []
    line = node.start_mark.line + 1
    if id(node) in open_:
        msg = "an alias to a collection that contains it (the document would contain itself)"
        return [ConfigProblem(loc, msg, has_value=False, line=line)]
    if id(node) in seen:
        return []
    seen.add(id(node))
    if depth > MAX_DEPTH:
        msg = f"the document is nested more than {MAX_DEPTH} levels deep here"
        return [ConfigProblem(loc, msg, has_value=False, line=line)]
    if isinstance(node, yaml.ScalarNode):
        why = scalar_problem(node, loader)
        return [] if why is None else [ConfigProblem(loc, why, _escaped(node.value), line=line)]
    want = COLLECTION_TAGS[type(node)]
    if node.tag != want:
        what = "mapping" if isinstance(node, yaml.MappingNode) else "sequence"
        msg = f"the YAML tag {short_tag(node.tag)} (on a {what}) is not allowed in a configuration"
        return [ConfigProblem(loc, msg, has_value=False, line=line)]
    open_.add(id(node))
    if isinstance(node, yaml.SequenceNode):
        out: list[ConfigProblem] = []
        for i, item in enumerate(node.value):
            out += node_problems(item, loader, (*loc, i), seen, depth + 1, open_)
    else:
        out = _mapping_problems(node, loader, loc, seen, depth, open_)
    open_.discard(id(node))
    return out


def _source_text(node: yaml.Node, limit: int = 40) -> str:
    """The node as written in the document (cut at ``limit`` characters)."""
    buf = node.start_mark.buffer
    if not isinstance(buf, str):
        return "?"
    text = " ".join(buf[node.start_mark.index : node.end_mark.index].split())
    return _escaped(text if len(text) <= limit else text[: limit - 1] + "…")


def _key_problem(key: yaml.Node, loader: yaml.SafeLoader, loc: tuple) -> ConfigProblem | None:
    kline = key.start_mark.line + 1
    if not isinstance(key, yaml.ScalarNode):
        got = "a mapping" if isinstance(key, yaml.MappingNode) else "a sequence"
        msg = f"a mapping key must be a string, not {got}"
        return ConfigProblem((*loc, _source_text(key)), msg, has_value=False, line=kline)
    where = (*loc, _escaped(key.value))
    why = scalar_problem(key, loader)
    if why is None and key.tag != _T + "str":
        kind = short_tag(key.tag).removeprefix("!!")
        why = f"a mapping key must be a string, not {kind} {key.value!r}; quote it"
    return None if why is None else ConfigProblem(where, why, has_value=False, line=kline)


def _mapping_problems(
    node: yaml.MappingNode,
    loader: yaml.SafeLoader,
    loc: tuple,
    seen: set[int],
    depth: int,
    open_: set[int],
) -> list[ConfigProblem]:
    out: list[ConfigProblem] = []
    first_line: dict[str, int] = {}
    for key, value in node.value:
        kline = key.start_mark.line + 1
        if isinstance(key, yaml.ScalarNode) and key.tag == _MERGE:
            # ``<<: *defaults`` merges a mapping (or a list of them) into this one
            merged = value.value if isinstance(value, yaml.SequenceNode) else [value]
            if not all(isinstance(m, yaml.MappingNode) for m in merged):
                msg = "a merge key (<<) takes a mapping or a list of mappings"
                out.append(ConfigProblem(loc, msg, has_value=False, line=kline))
                continue
            out += node_problems(value, loader, loc, seen, depth + 1, open_)
            continue
        problem = _key_problem(key, loader, loc)
        if problem is not None:
            out.append(problem)
            continue
        if key.value in first_line:
            msg = f"duplicate key {key.value!r} (first at line {first_line[key.value]})"
            out.append(ConfigProblem((*loc, key.value), msg, has_value=False, line=kline))
            continue
        first_line[key.value] = kline
        out += node_problems(value, loader, (*loc, key.value), seen, depth + 1, open_)
    return out
