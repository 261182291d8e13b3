"""File paths written in a configuration, resolved against the configuration's folder.

A configuration names files (a measured NCPA table, a DM's influence functions). A
relative path in it means "next to this configuration", as in every tool that reads a
file naming other files, not "relative to wherever the command happens to run": a field
typed :data:`ConfigFile` is resolved by :func:`resolve_paths` against the folder of the
configuration file when :func:`~morfeo_calib.config.loader.load_config` reads it (an
absolute path, ``~/…`` expanded, is kept as written). A configuration parsed from text
(:func:`~morfeo_calib.config.loader.parse_config`) keeps its paths as written.

The resolved path is absolute, so the configuration means the same files whichever
process (a dask worker, another working directory) uses it. Directories on other
machines (``compute.slurm.local_directory``, a path on the cluster's nodes) are not
files of the configuration and are not resolved.
"""

from __future__ import annotations

import os
import typing
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel


class RelativeToConfig:
    """Marker of a configuration field holding a file path (:data:`ConfigFile`)."""

    def __repr__(self) -> str:
        return "RelativeToConfig()"


#: A file named by the configuration: relative to the configuration file's folder.
ConfigFile = Annotated[str, RelativeToConfig()]


def _is_path(annotation: Any) -> bool:
    """Whether ``annotation`` is :data:`ConfigFile` (possibly inside ``X | None``)."""
    if any(isinstance(m, RelativeToConfig) for m in getattr(annotation, "__metadata__", ())):
        return True
    return any(_is_path(a) for a in typing.get_args(annotation) if a is not type(None))


def resolve_path(value: str, base: str | os.PathLike) -> str:
    """``value`` as an absolute path: expanded (``~``), then joined to ``base`` when relative."""
    p = Path(os.path.expanduser(value))
    return str(p if p.is_absolute() else Path(os.path.abspath(base)) / p)


def _resolve(obj: Any, base: Path) -> Any:
    if isinstance(obj, BaseModel):
        update = {}
        for name, info in type(obj).model_fields.items():
            value = getattr(obj, name)
            if _is_path(info.annotation) and isinstance(value, str):
                new = resolve_path(value, base)
            else:
                new = _resolve(value, base)
            if new is not value:
                update[name] = new
        return obj.model_copy(update=update) if update else obj
    if isinstance(obj, tuple):
        items = tuple(_resolve(v, base) for v in obj)
        return items if any(a is not b for a, b in zip(items, obj, strict=True)) else obj
    if isinstance(obj, dict):
        d = {k: _resolve(v, base) for k, v in obj.items()}
        return d if any(d[k] is not obj[k] for k in obj) else obj
    return obj


M = TypeVar("M", bound=BaseModel)


def resolve_paths(model: M, base: str | os.PathLike) -> M:
    """``model`` with every :data:`ConfigFile` field made absolute against ``base``
    (the configuration file's folder); the model itself when there is none to change."""
    return typing.cast(M, _resolve(model, Path(base)))
