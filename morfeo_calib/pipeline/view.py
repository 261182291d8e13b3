"""A read-only view of the configuration restricted to the fields a stage declares.

A stage's key hashes only the configuration fields it declares in ``Stage.reads``, so a
read of any other field would be a stale-cache bug (the product would not be rebuilt
when that field changes). :class:`ConfigView` makes the declaration binding: the stage's
``ctx.cfg`` is a view that returns a declared field (or anything below it) as it is,
walks into a model or list that holds declared fields, and raises
:class:`UndeclaredRead` (naming the stage and the dotted field) on anything else.

Paths are those of ``Stage.reads``: dotted field names, ``*`` for every element of a
list (``dms.*.pitch_m``). Views are read-only (assignment raises) and picklable (they
travel to the build's dask workers inside the blocks' closures).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pydantic import BaseModel


class UndeclaredRead(RuntimeError):
    """A stage read a configuration field it does not declare in ``reads``."""


def _parse(reads: Iterable[str]) -> frozenset[tuple[str, ...]]:
    return frozenset(tuple(p.split(".")) for p in reads)


class ConfigView:
    """The fields ``reads`` of ``obj`` (a :class:`SystemConfig` or a model inside it)."""

    def __init__(
        self,
        obj: Any,
        reads: Iterable[str] | frozenset[tuple[str, ...]],
        owner: str = "stage",
        prefix: tuple[str, ...] = (),
        record: set[str] | None = None,
    ):
        paths = reads if isinstance(reads, frozenset) else _parse(reads)
        object.__setattr__(self, "_record", record)
        object.__setattr__(self, "_obj", obj)
        object.__setattr__(self, "_paths", paths)
        object.__setattr__(self, "_owner", owner)
        object.__setattr__(self, "_prefix", prefix)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # pickling and copy probe private names: not fields
            raise AttributeError(name)
        full = (*self._prefix, name)
        if any(full[: len(p)] == p for p in self._paths):  # declared (or below one)
            return getattr(self._obj, name)
        if any(p[: len(full)] == full for p in self._paths):  # holds declared fields
            return _wrap(getattr(self._obj, name), self._paths, self._owner, full, self._record)
        dotted = ".".join(full)
        if self._record is not None:  # tracing: note the leaf reads, do not stop
            value = getattr(self._obj, name)
            if isinstance(value, BaseModel | list | tuple):
                return _wrap(value, self._paths, self._owner, full, self._record)
            self._record.add(dotted.replace(".*", ""))
            return value
        kind = (
            "configuration field"
            if name in getattr(type(self._obj), "model_fields", {})
            else "attribute (not a declared field)"
        )
        raise UndeclaredRead(
            f"{self._owner} read {kind} {dotted!r}, which its reads do not declare "
            f"(declared: {', '.join(sorted('.'.join(p) for p in self._paths)) or 'none'}); "
            f"add it to the stage's reads so that its key depends on it"
        )

    def __setattr__(self, name: str, value: Any) -> None:
        raise TypeError(f"the configuration seen by {self._owner} is read-only")

    def declared_slice(self, reads: Iterable[str]) -> dict[str, Any]:
        """:func:`~morfeo_calib.pipeline.keys.config_slice` of declared fields only (e.g.
        a memo keyed by the fields a stage's result depends on)."""
        from morfeo_calib.pipeline.keys import config_slice

        reads = tuple(reads)
        for path in reads:
            full = (*self._prefix, *path.split("."))
            if not any(full[: len(p)] == p for p in self._paths):
                raise UndeclaredRead(
                    f"{self._owner} read configuration field {'.'.join(full)!r}, which its "
                    "reads do not declare"
                )
        return config_slice(self._obj, reads)

    def model_copy(self, *, update: dict[str, Any]) -> ConfigView:
        """A view of a copy with ``update`` applied, as pydantic's ``model_copy``: every
        updated field must be declared (a stage may derive a configuration, e.g. the NGS
        asterism turned by the field rotation, only from fields its key depends on)."""
        for name in update:
            full = (*self._prefix, name)
            if not any(full[: len(p)] == p for p in self._paths):
                raise UndeclaredRead(
                    f"{self._owner} derived a configuration with field "
                    f"{'.'.join(full)!r}, which its reads do not declare"
                )
        copy = self._obj.model_copy(update=update)
        return ConfigView(copy, self._paths, self._owner, self._prefix, self._record)

    def __repr__(self) -> str:
        where = ".".join(self._prefix) or type(self._obj).__name__
        return f"ConfigView({where}, {len(self._paths)} declared paths, {self._owner})"


def _wrap(
    value: Any,
    paths: frozenset[tuple[str, ...]],
    owner: str,
    full: tuple[str, ...],
    record: set[str] | None,
) -> Any:
    if isinstance(value, BaseModel):
        return ConfigView(value, paths, owner, full, record)
    if isinstance(value, list | tuple):
        return tuple(_wrap(v, paths, owner, (*full, "*"), record) for v in value)
    return value


def restricted(
    cfg: Any, reads: Iterable[str], owner: str = "stage", record: set[str] | None = None
) -> ConfigView:
    """``cfg`` seen through ``reads`` (see :class:`ConfigView`). With ``record`` (a set),
    an undeclared read does not raise: its dotted path (list indices dropped) is added to
    ``record`` and the value returned — a tracer for finding what a stage really reads."""
    return ConfigView(cfg, reads, owner, record=record)
