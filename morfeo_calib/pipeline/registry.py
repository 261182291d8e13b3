"""The default stage graph: every stage the project ships, in one place.

Each stage module defines a module-level ``STAGE`` (a :class:`Stage`) or ``STAGES`` (a
tuple of them); the list below is the only place that knows them all.
"""

from __future__ import annotations

import importlib

from morfeo_calib.pipeline.graph import StageGraph

#: Modules defining ``STAGE``, in no particular order (the graph orders them).
STAGE_MODULES: tuple[str, ...] = (
    "morfeo_calib.control.stage",
    "morfeo_calib.modes.stage",
    "morfeo_calib.interaction.stage",
    "morfeo_calib.tomography.stage",
    "morfeo_calib.tomography.ngs_stage",
    "morfeo_calib.projection.stage",
    "morfeo_calib.ncpa.stage",
)


def default_graph() -> StageGraph:
    stages = []
    for name in STAGE_MODULES:
        mod = importlib.import_module(name)
        stages.extend(getattr(mod, "STAGES", None) or (mod.STAGE,))
    return StageGraph(stages)
