"""Which gate checks judged which products (issue 29: coverage as a rule, not a list).

Every check of the gate lists the store keys of the products whose data it read
(:attr:`~morfeo_calib.runner.checks.GateCheck.products`); the helpers of the first part
give those key sets for the gate's loops (:func:`loop_keys`: what a closed loop applied,
the look-up-table entries of the validity patterns it met, not the others).

The second part judges the coverage of a condition node (:func:`coverage_checks`): the
*node's products* (:func:`node_products`) are those the pipeline plans for the
configuration at the gate's node (every stage of the default graph; the build's
manifest first, as the runner loads them) that the store holds — a versioned product
(one that records ``inputs.parent``, the NCPA LUT updated from telemetry) by its newest
version, the one the RTC loads — and the products of the types no stage writes that
the store holds for this configuration at that elevation (when they carry one). Each is
judged by the :class:`~morfeo_calib.products.registry.GateCoverage` of its stage (or of
its type): a product the RTC reads is *judged* when a check whose name matches one of the
declared patterns lists its key. A product the RTC reads that no such check judged, or
one of an undeclared stage or type, is named by the error check ``products_unjudged``
(value: their number, must be ≤ 0); the report's ``coverage`` section gives, per key,
its type, stage, conditions, declared kinds and every check that read it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from morfeo_calib.products.registry import GateCoverage
from morfeo_calib.runner.checks import GateCheck, check

#: Name of the check that fails on a product the RTC reads and no check judged.
UNJUDGED = "products_unjudged"

# --------------------------------------------------------------------------- key sets


def _get(keys: Mapping[str, str], *names: str) -> tuple[str, ...]:
    return tuple(k for k in (keys.get(n) for n in names) if k)


def lut_keys(keys: Mapping[str, str], loop: str, labels: Iterable[str] | None = None):
    """Keys of the ``multirate_lut`` entries of ``loop`` (``lo`` | ``ref``) for the
    pattern ``labels`` (``"110"`` …; ``None``: every entry loaded)."""
    prefix = f"multirate_lut/{loop}/"
    if labels is None:
        return tuple(v for k, v in keys.items() if k.startswith(prefix))
    return _get(keys, *(prefix + lab for lab in labels))


def ho_keys(keys: Mapping[str, str]) -> tuple[str, ...]:
    """The HO loop's products: command and POLC matrices, modal basis, filters."""
    return _get(keys, "command_matrix", "polc", "modal_basis", "temporal_filters")


def lo_keys(keys: Mapping[str, str], labels: Iterable[str] | None = None) -> tuple[str, ...]:
    """The LO loop's products: its combiner (``lo_reconstructor``), the filters and the
    LO look-up-table entries of ``labels`` (:func:`lut_keys`)."""
    return _get(keys, "lo_reconstructor", "temporal_filters") + lut_keys(keys, "lo", labels)


def truth_keys(keys: Mapping[str, str], labels: Iterable[str] | None = None) -> tuple[str, ...]:
    """The Ref loop's products: ``ref_reconstructor`` (its modes per layer), the
    projection and Π (``Π P E``), the modal basis, the filters and the Ref entries."""
    base = _get(keys, "ref_reconstructor", "projection", "virtual_to_physical", "modal_basis",
                "temporal_filters")  # fmt: skip
    return base + lut_keys(keys, "ref", labels)


def used_patterns(ngs: Mapping, loop: str) -> list[str]:
    """The validity patterns a run applied (``LoopResult.ngs["lo_patterns"]`` …)."""
    return [lab for lab, n in dict(ngs.get(f"{loop}_patterns", {})).items() if n]


def loop_keys(products, result) -> tuple[str, ...]:
    """What the closed loop of ``result`` (a :class:`~morfeo_calib.runner.loop.
    LoopResult`) on ``products`` applied: the HO products, and the LO / Ref products of
    the loops that ran with the entries of the patterns they met."""
    keys, ngs = products.keys, result.ngs
    out = ho_keys(keys)
    if products.lo is not None and ngs.get("lo_loop") == "products":
        out += lo_keys(keys, used_patterns(ngs, "lo"))
    if products.truth is not None and ngs.get("truth_loop"):
        out += truth_keys(keys, used_patterns(ngs, "ref"))
    return tuple(dict.fromkeys(out))


# --------------------------------------------------------------------------- coverage


@dataclass(frozen=True)
class NodeProduct:
    """One product of the node judged: its key, type, stage (``None``: a type no stage
    writes), conditions and the declaration that says how the gate judges it."""

    key: str
    product: str
    stage: str | None
    conditions: dict
    gate: GateCoverage | None


def newest_version(store, key: str) -> str:
    """The newest product descending from ``key`` by ``inputs.parent`` links (itself
    when none does): the longest chain, the most recent at equal length (the rule of
    :func:`~morfeo_calib.ncpa.lut.lut_head`)."""
    product = store.entry(key).product
    children: dict[str, list] = {}
    for e in store.entries(product):
        parent = e.inputs.get("parent")
        if parent:
            children.setdefault(parent, []).append(e)
    if not children:
        return key
    best, stack = (0, "", key), [(key, 0, "")]
    while stack:
        k, depth, created = stack.pop()
        if (depth, created) > best[:2]:
            best = (depth, created, k)
        stack += [(c.key, depth + 1, c.created_utc) for c in children.get(k, [])]
    return best[2]


def node_products(cfg, store, elevation_deg: float, node: Mapping | None = None):
    """The products the gate must judge at the node (module docstring), in plan order."""
    from morfeo_calib.config.loader import config_sha256
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products import registry
    from morfeo_calib.products.canonical import canonical_json

    sha = config_sha256(cfg)
    conds = {"elevation_deg": float(elevation_deg), **dict(node or {})}
    recorded = store.manifest(sha, conds)
    graph = default_graph()
    out: dict[str, NodeProduct] = {}
    for it in plan(cfg, graph, store, None, [conds]):
        key = recorded.get((it.stage.product, canonical_json(it.conditions)))
        if key is None or not store.has(key):
            key = it.key
        if not store.has(key):
            continue
        key = newest_version(store, key)
        out.setdefault(
            key,
            NodeProduct(
                key, it.stage.product, it.stage.name, dict(it.conditions), it.stage.gate
            ),  # fmt: skip
        )
    written = {graph[n].product for n in graph.names()}
    for name in registry.names():
        if name in written:
            continue
        gate = registry.get(name).gate
        for e in store.entries(name):
            el = e.conditions.get("elevation_deg")
            if e.config_sha256 != sha or (el is not None and not _same(el, elevation_deg)):
                continue
            out.setdefault(e.key, NodeProduct(e.key, name, None, dict(e.conditions), gate))
    return list(out.values())


def _same(a, b) -> bool:
    return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=1e-9)


def judged(p: NodeProduct, checks: Iterable[GateCheck]) -> bool:
    """Whether a check declared for ``p`` (by name) read it (by key)."""
    return p.gate is not None and any(
        p.key in c.products and p.gate.judged_by(c.name) for c in checks
    )


def coverage_section(nodes: Iterable[NodeProduct], checks: Iterable[GateCheck]) -> dict:
    """``{key: {product, stage, conditions, kinds, read_by_rtc, judged, checks}}``: every
    check that read the product (by name, in the gate's order)."""
    checks = [c for c in checks if c.name != UNJUDGED]
    out = {}
    for p in nodes:
        out[p.key] = {
            "product": p.product,
            "stage": p.stage,
            "conditions": p.conditions,
            "kinds": list(p.gate.kinds) if p.gate else [],
            "read_by_rtc": p.gate.read_by_rtc if p.gate else None,
            "judged": judged(p, checks),
            "checks": [c.name for c in checks if p.key in c.products],
        }
    return out


def unjudged(nodes: Iterable[NodeProduct], checks: Iterable[GateCheck]) -> list[NodeProduct]:
    """The products the RTC reads (or undeclared) that no declared check judged."""
    checks = [c for c in checks if c.name != UNJUDGED]
    return [p for p in nodes if (p.gate is None or p.gate.read_by_rtc) and not judged(p, checks)]


def coverage_checks(nodes: list[NodeProduct], checks: tuple[GateCheck, ...]):
    """``(coverage section, the products_unjudged check)`` of ``checks`` on ``nodes``."""
    missing = unjudged(nodes, checks)
    c = check(UNJUDGED, len(missing), 0, "<=", "product", products=[p.key for p in missing])
    return coverage_section(nodes, checks), c
