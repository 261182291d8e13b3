"""The configurations shipped with the package (``data/configs`` in a checkout,
``morfeo_calib/configs`` in an installed wheel), found through :mod:`importlib.resources`
so that an installed package needs no checkout: ``shipped_config("mini")``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from morfeo_calib.errors import MorfeoError

_PACKAGE = "morfeo_calib.configs"


def shipped_configs() -> dict[str, Path]:
    """Name (file stem) → path of every shipped configuration, sorted by name."""
    root = resources.files(_PACKAGE)
    found = {p.name.removesuffix(".yaml"): Path(str(p)) for p in root.iterdir()
             if p.name.endswith(".yaml")}  # fmt: skip
    return dict(sorted(found.items()))


def shipped_config(name: str) -> Path:
    """The path of the shipped configuration ``name`` (``"mini"``, ``"morfeo"``); a
    :class:`~morfeo_calib.errors.MorfeoError` (exit 2) listing the known names otherwise."""
    known = shipped_configs()
    try:
        return known[name]
    except KeyError:
        raise MorfeoError(
            f"no shipped configuration {name!r} (known: {', '.join(known)})"
        ) from None
