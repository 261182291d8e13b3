"""The default stage graph: every stage the project ships.

Each concept package's ``stage`` module defines a module-level ``STAGE`` (a
:class:`Stage`) or ``STAGES`` (a tuple of them); :func:`morfeo_calib.plugins.stage_modules`
finds them by name, so a new stage touches its own package only.
"""

from __future__ import annotations

import importlib

from morfeo_calib.pipeline.graph import StageGraph
from morfeo_calib.pipeline.stage import Stage
from morfeo_calib.plugins import stage_modules, stages_of


def stage_module_names() -> tuple[str, ...]:
    """The modules the default graph is made of (discovered, sorted)."""
    return stage_modules()


def default_graph() -> StageGraph:
    stages: list[Stage] = []
    for name in stage_module_names():
        stages.extend(stages_of(importlib.import_module(name)))
    return StageGraph(stages)
