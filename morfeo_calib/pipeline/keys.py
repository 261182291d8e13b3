"""Content-hash product keys.

``key = sha256(canonical JSON of {stage, version, schema_version, config slice, input keys,
conditions})`` — ``schema_version`` is that of the product type the stage writes, so a
layout change rebuilds its products (DESIGN: "Product keys").
The config slice holds only the fields the stage declares it reads (dotted paths into
the resolved configuration, defaults included; ``*`` maps over a list's elements); the
conditions only those the stage depends on. Building twice therefore finds every key in
the store, and changing one field changes the keys of exactly the stages that read it
and of their descendants.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from morfeo_calib.config.models import OMITTED_AT_DEFAULT, SystemConfig
from morfeo_calib.products.canonical import canonical_json

if TYPE_CHECKING:
    from morfeo_calib.pipeline.view import ConfigView

#: Condition values are rounded before hashing so that 57.3 and 57.300000000001 agree.
CONDITION_DECIMALS = 9


def _get(tree: Any, path: str) -> Any:
    """The value at the dotted ``path``; a ``*`` part maps the rest of the path over the
    elements of a list (``dms.*.pitch_m`` → the pitch of every DM, in order)."""
    return _walk(tree, path.split("."), path)


class _AtDefault:
    """A field left out of the dump at its default (``OMITTED_AT_DEFAULT``)."""

    def __init__(self, value: Any):
        self.value = value


def _walk(cur: Any, parts: list[str], path: str) -> Any:
    for i, part in enumerate(parts):
        if part == "*":
            if not isinstance(cur, list):
                raise KeyError(f"configuration field before '*' in {path!r} is not a list")
            return [_walk(el, parts[i + 1 :], path) for el in cur]
        if isinstance(cur, Mapping) and part not in cur and part in OMITTED_AT_DEFAULT:
            if i + 1 < len(parts):
                raise KeyError(f"configuration path {path!r} goes below a defaulted field")
            return _AtDefault(OMITTED_AT_DEFAULT[part])
        if not isinstance(cur, Mapping) or part not in cur:
            raise KeyError(f"configuration has no field {path!r}")
        cur = cur[part]
    return cur


def _all_default(v: Any) -> bool:
    return isinstance(v, _AtDefault) or (
        isinstance(v, list) and bool(v) and all(_all_default(x) for x in v)
    )


def _resolve(v: Any) -> Any:
    if isinstance(v, _AtDefault):
        return v.value
    if isinstance(v, list):
        return [_resolve(x) for x in v]
    return v


def config_slice(cfg: SystemConfig | ConfigView, reads: Iterable[str]) -> dict[str, Any]:
    """The values of the dotted ``reads`` paths in the resolved configuration (a stage's
    restricted :class:`~morfeo_calib.pipeline.view.ConfigView` answers for its declared
    fields only). A field of ``OMITTED_AT_DEFAULT`` at its default everywhere is left
    out of the slice (the key is that of a configuration without the field); set
    anywhere, the path holds every element's value."""
    if not isinstance(cfg, SystemConfig) and hasattr(type(cfg), "declared_slice"):
        return cfg.declared_slice(reads)
    dump = cfg.model_dump(mode="json")
    out = {}
    for path in sorted(set(reads)):
        v = _get(dump, path)
        if not _all_default(v):
            out[path] = _resolve(v)
    return out


def normalise_conditions(conditions: Mapping[str, Any], keep: Iterable[str]) -> dict[str, Any]:
    """Keep the conditions a stage depends on; round floats for stable hashing."""
    out: dict[str, Any] = {}
    for name in sorted(set(keep)):
        if name not in conditions:
            continue
        v = conditions[name]
        if isinstance(v, float):
            v = round(v, CONDITION_DECIMALS)
        out[name] = v
    return out


def stage_key(
    stage: str,
    version: int,
    slice_: Mapping[str, Any],
    input_keys: Mapping[str, str],
    conditions: Mapping[str, Any],
    *,
    schema_version: int,
) -> str:
    doc = {
        "stage": stage,
        "version": version,
        "schema_version": schema_version,
        "config": dict(slice_),
        "inputs": dict(sorted(input_keys.items())),
        "conditions": dict(conditions),
    }
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()
