"""The default stage graph: every stage the project ships, in one place.

Each stage module defines a module-level ``STAGE`` (a :class:`Stage`); the list below is
the only place that knows them all.
"""

from __future__ import annotations

import importlib

from morfeo_calib.pipeline.graph import StageGraph

#: Modules defining ``STAGE``, in no particular order (the graph orders them).
STAGE_MODULES: tuple[str, ...] = (
    "morfeo_calib.control.stage",
    "morfeo_calib.modes.stage",
    "morfeo_calib.interaction.stage",
)


def default_graph() -> StageGraph:
    return StageGraph(importlib.import_module(m).STAGE for m in STAGE_MODULES)
