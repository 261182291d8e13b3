"""The products of a schedule node, through the pipeline's key planning.

An HO node needs the command matrix, the POLC matrix and the degraded command matrices
(and what they are built from); an LO node the LO reconstructor and the LO multirate
tables; a Ref node the Ref reconstructor, the Ref multirate tables and the Ref gain table
(``ref_gain_lut``: its gains follow the modal noise propagation of the Ref reconstructor,
which turns with the asterism at each field-rotation node). The keys are the
pipeline's (:func:`~morfeo_calib.pipeline.build.plan`), so a node built by ``schedule
build`` or by ``build`` is found by both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.pipeline.build import PlanItem, plan
from morfeo_calib.pipeline.graph import StageGraph
from morfeo_calib.products.canonical import canonical_json

TARGETS = {
    "ho": ("command_matrix", "polc", "degraded_command_matrix"),
    "lo": ("lo_reconstructor", "multirate_lut"),
    "ref": ("ref_reconstructor", "multirate_lut", "ref_gain_lut"),
}


def node_items(
    cfg: SystemConfig, graph: StageGraph, store, loop: str, conditions: Mapping[str, Any]
) -> list[PlanItem]:
    """The plan of one node of ``loop`` (the multirate tables of that loop only)."""
    items = plan(cfg, graph, store, TARGETS[loop], [dict(conditions)])
    if loop == "ho":
        return items
    return [it for it in items if it.conditions.get("loop", loop) == loop]


def nodes_items(
    cfg: SystemConfig, graph: StageGraph, store, loop: str, nodes: list[Mapping[str, Any]]
) -> list[PlanItem]:
    """The plan of several nodes of ``loop``, each product once (node-independent
    products such as the modal bases and the projection are shared)."""
    out, seen = [], set()
    for n in nodes:
        for it in node_items(cfg, graph, store, loop, n):
            if it.key not in seen:
                seen.add(it.key)
                out.append(it)
    return out


class NodeCatalog:
    """Memoised node plans (a night visits most nodes more than once)."""

    def __init__(self, cfg: SystemConfig, graph: StageGraph, store):
        self.cfg, self.graph, self.store = cfg, graph, store
        self._cache: dict[str, list[PlanItem]] = {}

    def items(self, loop: str, conditions: Mapping[str, Any]) -> list[PlanItem]:
        tag = loop + canonical_json(dict(conditions))
        if tag not in self._cache:
            self._cache[tag] = node_items(self.cfg, self.graph, self.store, loop, conditions)
        return self._cache[tag]

    def summary(self, loop: str, conditions: Mapping[str, Any]) -> dict[str, Any]:
        """Keys by stage (one per product; fan-outs list several) and what is missing."""
        keys: dict[str, list[str]] = {}
        missing = []
        for it in self.items(loop, conditions):
            keys.setdefault(it.stage.name, []).append(it.key)
            if not it.cached:
                missing.append(it.key)
        n = sum(len(v) for v in keys.values())
        return {"keys": keys, "n_products": n, "missing": missing, "in_store": not missing}
