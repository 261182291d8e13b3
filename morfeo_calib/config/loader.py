"""Load a YAML configuration into a :class:`SystemConfig`, with precise error reports.

Every problem — malformed YAML, duplicate key, wrong type, unknown key, missing field,
unphysical value — becomes a :class:`~morfeo_calib.errors.ConfigProblem` naming its
YAML path, the offending value and the line in the file; all of them are raised
together as one :class:`~morfeo_calib.errors.ConfigError`.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.config.paths import resolve_paths
from morfeo_calib.config.validators import physical_problems
from morfeo_calib.config.yaml_checks import node_problems
from morfeo_calib.errors import ConfigError, ConfigProblem
from morfeo_calib.products.canonical import canonical_json

#: Largest configuration file read [bytes] (the full MORFEO configuration is ~10 KB).
MAX_CONFIG_BYTES = 1 << 20
#: Most YAML nodes a document may expand to, aliases followed (``*a`` counts the whole
#: anchored subtree each time it is used): a "billion laughs" document is refused before
#: anything walks it.
MAX_YAML_NODES = 100_000


class _Loader(yaml.SafeLoader):
    """Safe loader that refuses duplicate keys and reads ``5.0e6`` as a number.

    PyYAML follows YAML 1.1, where a float needs a dot and a signed exponent
    (``5.0e+6``); YAML 1.2 and every other tool read ``5.0e6`` and ``1e-3`` as numbers,
    so they are numbers here too (strict validation refuses strings for numbers).
    """


# No implicit timestamps or ``=`` values: ``2026-12-18`` and ``=`` are strings, as in
# YAML 1.2 (no field is a date; an explicit ``!!timestamp`` is refused with the other
# tags, config/yaml_checks.py).
_NOT_IMPLICIT = {"tag:yaml.org,2002:timestamp", "tag:yaml.org,2002:value"}
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in _NOT_IMPLICIT]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # ``<<: *base``: its keys may be overridden here (flatten_mapping)
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"duplicate key {key!r} (first at line {seen[key]})",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _expanded_size(node: yaml.Node | None, memo: dict[int, int] | None = None) -> int:
    """Number of nodes of the document with every alias expanded (computed on the
    shared node graph, so in time linear in the file, however large the expansion)."""
    if node is None:
        return 0
    memo = {} if memo is None else memo
    if id(node) in memo:
        return memo[id(node)]
    memo[id(node)] = 1  # a cycle (an alias inside its anchor) counts once: refused later
    n = 1
    if isinstance(node, yaml.MappingNode):
        n += sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    elif isinstance(node, yaml.SequenceNode):
        n += sum(_expanded_size(v, memo) for v in node.value)
    memo[id(node)] = n
    return n


def _checked_value(node: yaml.Node | None, source: str) -> Any:
    """The Python value of the composed document (the text is not parsed again), once
    :func:`~morfeo_calib.config.yaml_checks.node_problems` finds nothing to refuse."""
    if node is None:
        return None
    loader = _Loader("")
    try:
        problems = node_problems(node, loader)
        if problems:
            raise ConfigError(problems, source)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _as_tuples(data: Any) -> Any:
    """YAML lists as tuples (the models' sequence type; strict validation takes no list)."""
    if isinstance(data, list):
        return tuple(_as_tuples(v) for v in data)
    if isinstance(data, dict):
        return {k: _as_tuples(v) for k, v in data.items()}
    return data


def _line_index(node: yaml.Node | None, loc: tuple = (), out: dict | None = None) -> dict:
    """Map every location tuple of the document to its 1-based line."""
    out = {} if out is None else out
    if node is None:
        return out
    out[loc] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            key = k.value
            out[loc + (key,)] = k.start_mark.line + 1
            _line_index(v, loc + (key,), out)
            out[loc + (key,)] = k.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _line_index(v, loc + (i,), out)
    return out


def _line_for(lines: dict, loc: tuple) -> int | None:
    while loc:
        if loc in lines:
            return lines[loc]
        loc = loc[:-1]
    return lines.get(())


def _value_at(data: Any, loc: tuple) -> tuple[bool, Any]:
    cur = data
    for part in loc:
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            return False, None
    return True, cur


def _pydantic_problems(exc: ValidationError, data: Any, lines: dict) -> list[ConfigProblem]:
    out = []
    for err in exc.errors(include_url=False):
        # Drop pydantic's union/discriminator tags ("integrator", "function-after[...]").
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and ("[" in p or p in _TAGS)))
        msg = err["msg"]
        if err["type"] == "missing":
            prob = ConfigProblem(loc, "required field is missing", has_value=False)
        elif err["type"] == "extra_forbidden":
            prob = ConfigProblem(loc, "unknown key (not part of the schema)", has_value=False)
        else:
            found, val = _value_at(data, loc)
            prob = ConfigProblem(loc, msg, val if found else err.get("input"))
        out.append(
            ConfigProblem(prob.loc, prob.message, prob.value, prob.has_value, _line_for(lines, loc))
        )
    return out


_TAGS = {"integrator", "iir"}


def parse_config(text: str, source: str = "<string>") -> SystemConfig:
    """Parse YAML text into a validated configuration; raises :class:`ConfigError`."""
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(
            [
                ConfigProblem(
                    (),
                    f"the configuration is larger than {MAX_CONFIG_BYTES} bytes",
                    has_value=False,
                )
            ],
            source,
        )
    try:
        node = yaml.compose(text, Loader=_Loader)
        size = _expanded_size(node)
        if size > MAX_YAML_NODES:
            raise ConfigError(
                [
                    ConfigProblem(
                        (),
                        f"the document expands to {size:.3g} YAML nodes (aliases followed), "
                        f"more than the bound {MAX_YAML_NODES}",
                        has_value=False,
                    )
                ],
                source,
            )
        data = _checked_value(node, source)
    except RecursionError:
        raise ConfigError(
            [ConfigProblem((), "the document is nested too deeply", has_value=False)], source
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        if isinstance(exc, yaml.reader.ReaderError):  # a control character, say
            line = text.count("\n", 0, exc.position) + 1
            c = exc.character
            char = f"U+{c:04X}" if isinstance(c, int) else repr(c)
            problem = f"the character {char} is not allowed in YAML ({exc.reason})"
        raise ConfigError(
            [ConfigProblem((), f"malformed YAML: {problem}", has_value=False, line=line)],
            source,
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(
            [ConfigProblem((), "the file must hold a YAML mapping", type(data).__name__)],
            source,
        )
    lines = _line_index(node)
    try:
        # strict: a number must be written as a number, a boolean as a boolean
        # (``n_subap: true`` and ``n_subap: "10"`` are refused, not read as 1 and 10)
        cfg = SystemConfig.model_validate(_as_tuples(data), strict=True)
    except ValidationError as exc:
        raise ConfigError(_pydantic_problems(exc, data, lines), source) from None
    # The physical and cross-field checks (config/validators.py) need derived geometry:
    # they run here, on the typed model, so that the models stay pure data.
    problems = physical_problems(cfg)
    if problems:
        probs = [
            ConfigProblem(p.loc, p.message, p.value, p.has_value, _line_for(lines, p.loc))
            for p in problems
        ]
        raise ConfigError(probs, source) from None
    return cfg


def load_config(path: str | Path) -> SystemConfig:
    """Read and validate a YAML configuration file; raises :class:`ConfigError`. Relative
    file paths in it are resolved against the file's folder (:mod:`.paths`)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:  # bounded: /dev/zero or a huge file is not read whole
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(
                [
                    ConfigProblem(
                        (),
                        f"not a configuration: larger than {MAX_CONFIG_BYTES} bytes",
                        has_value=False,
                    )
                ],
                str(p),
            )
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError([ConfigProblem((), "file not found", has_value=False)], str(p)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            [ConfigProblem((), f"cannot read the file: {exc}", has_value=False)], str(p)
        ) from None
    return resolve_paths(parse_config(text, str(p)), p.parent)


def config_sha256(cfg: SystemConfig) -> str:
    """SHA-256 of the configuration's resolved values (defaults included)."""
    return hashlib.sha256(canonical_json(cfg.model_dump(mode="json")).encode()).hexdigest()
