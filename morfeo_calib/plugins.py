"""Where the stages live: each concept package's ``stage`` module, found by name.

A concept package ``morfeo_calib/<concept>/`` that writes products has a ``stage.py``
defining a module-level ``STAGE`` (a :class:`~morfeo_calib.pipeline.stage.Stage`) or
``STAGES`` (a tuple of them); each stage carries its product type (datasets, units, dims,
schema version). :func:`stage_modules` lists those modules without importing them, so the
low layers (``products``) can find the declarations without an import edge to the
stages: adding a stage touches its own package only.
"""

from __future__ import annotations

import pkgutil
from pathlib import Path
from types import ModuleType
from typing import Any

_PACKAGE = "morfeo_calib"
_ROOT = Path(__file__).resolve().parent

#: Packages whose ``stage`` module is not a concept's stages (``pipeline.stage`` defines
#: what a stage is).
_FRAMEWORK = frozenset({"pipeline"})

#: Extra stage modules outside the ``<concept>/stage.py`` convention (tests, plugins).
EXTRA_STAGE_MODULES: list[str] = []


def stage_modules() -> tuple[str, ...]:
    """Dotted names of every ``morfeo_calib.<concept>.stage`` module, sorted, then
    :data:`EXTRA_STAGE_MODULES`."""
    found = []
    for info in pkgutil.iter_modules([str(_ROOT)]):
        if (
            info.ispkg
            and info.name not in _FRAMEWORK
            and (_ROOT / info.name / "stage.py").is_file()
        ):
            found.append(f"{_PACKAGE}.{info.name}.stage")
    return tuple(sorted(found)) + tuple(m for m in EXTRA_STAGE_MODULES if m not in found)


def stages_of(module: ModuleType) -> tuple[Any, ...]:
    """The stages a stage module defines (``STAGES``, else ``(STAGE,)``)."""
    stages = getattr(module, "STAGES", None)
    if stages is None:
        stage = getattr(module, "STAGE", None)
        if stage is None:
            raise AttributeError(f"stage module {module.__name__} defines neither STAGE nor STAGES")
        stages = (stage,)
    return tuple(stages)
