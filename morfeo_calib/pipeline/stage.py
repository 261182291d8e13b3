"""What a stage is: a pure function of a configuration slice, conditions and input products.

A :class:`Stage` declares

* ``name`` and the ``product_type`` it writes (one product per condition node): the
  :class:`~morfeo_calib.products.registry.ProductType` declared next to the stage, with
  its datasets (names or patterns, units, dims) and schema version — the registry and
  ``schemas/products.json`` are generated from these declarations; a bare type name is
  accepted for a type registered elsewhere (tests, plugins);
* ``inputs``: the stages whose products it consumes; ``input_datasets``, for an input
  of which it reads only some datasets, their name patterns (the build then holds and
  reads only those: :mod:`~morfeo_calib.pipeline.holding`);
* ``reads``: the configuration fields it reads, as dotted paths into the resolved
  configuration (``"telescope"``, ``"atmosphere.outer_scale_m"``, ``"wfs"``). Only these
  enter its key, so changing any other field leaves it cached;
* ``conditions``: which observing conditions it depends on (``"elevation_deg"``…);
  the others are dropped from its key and its product's ``conditions`` attribute;
* ``version``: bumped when the stage's algorithm changes (the product type's
  ``schema_version``, bumped when its layout changes, enters the key as well);
* ``compute(ctx) -> StageResult``: the maths; it sees only ``ctx``: ``ctx.cfg`` is a
  read-only view of the configuration restricted to ``reads`` and its inputs' reads
  (transitively: they enter its key through the input keys)
  (:class:`~morfeo_calib.pipeline.view.ConfigView`: reading any other field raises
  :class:`~morfeo_calib.pipeline.view.UndeclaredRead`), its conditions, its inputs,
  ``ctx.map`` for independent blocks and ``ctx.release(input)`` to free an input it has
  copied what it needs from;
* ``estimate(cfg) -> Estimate``: memory and FLOPs, for ``build --dry-run``; a fan-out
  stage whose cost depends on the variant gives ``variant_estimate(cfg, conditions)``
  instead (the node's conditions merged with the variant's), see :meth:`Stage.cost`;
* ``variants(cfg) -> list[dict]`` (optional, given the same restricted view): a
  fan-out — the stage writes one product per variant, each variant's entries merged
  into the node's conditions (e.g. one reconstructor per sensor-validity pattern,
  catalogued by ``validity``). A fan-out stage cannot be the input of another stage
  (its products are looked up by their conditions instead).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.products import registry
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import GateCoverage, ProductType


@dataclass(frozen=True)
class Estimate:
    """Rough cost of one stage run: peak bytes held and floating-point operations."""

    memory_bytes: float = 0.0
    flops: float = 0.0


@dataclass
class StageResult:
    """What ``compute`` returns: the datasets and free-form JSON metadata."""

    datasets: dict[str, Dataset]
    metadata: dict[str, Any] = field(default_factory=dict)


class StageContext:
    """Everything a stage may see while it computes.

    ``inputs`` maps an input stage name to its :class:`Product`; ``map(fn, items)``
    runs ``fn`` over independent blocks on the build's executor (dask) and returns the
    results in order; ``release(name)`` says the stage is done with an input (see there).
    """

    def __init__(
        self,
        cfg: Any,
        conditions: Mapping[str, Any],
        inputs: Mapping[str, Product],
        mapper: Callable[[Callable, list], list],
        progress: Callable[[int, int], None] | None = None,
        on_release: Callable[[str], None] | None = None,
    ):
        self.cfg = cfg
        self.conditions = dict(conditions)
        self.inputs = dict(inputs)
        self._mapper = mapper
        self._progress = progress
        self._on_release = on_release

    def release(self, name: str) -> None:
        """The stage no longer needs input ``name``: the context drops it and the build
        may free its arrays (a later stage reads it again from the store). A full-scale
        input is several GiB; a stage that has copied what it needs releases it before its
        big allocations, so that the node's peak memory is the stage's own work."""
        self.inputs.pop(name)
        if self._on_release is not None:
            self._on_release(name)

    def map(self, fn: Callable, items: Iterable) -> list:
        return self._mapper(fn, list(items))

    def progress(self, done: int, total: int) -> None:
        if self._progress is not None:
            self._progress(done, total)

    def input_array(self, stage: str, dataset: str) -> np.ndarray:
        return self.inputs[stage].datasets[dataset].data

    @property
    def zenith_angle_deg(self) -> float:
        """Zenith angle [deg] of this node (from its elevation), or the configuration's."""
        el = self.conditions.get("elevation_deg")
        return self.cfg.atmosphere.zenith_angle_deg if el is None else zenith_from_elevation(el)


@dataclass(frozen=True)
class Stage:
    name: str
    product_type: ProductType | str
    compute: Callable[[StageContext], StageResult]
    reads: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    conditions: tuple[str, ...] = ()
    version: int = 1
    description: str = ""
    estimate: Callable[[SystemConfig], Estimate] = lambda cfg: Estimate()
    #: given the restricted view of the configuration (a ConfigView, duck-typed)
    variants: Callable[[Any], list[dict[str, Any]]] | None = None
    #: the cost of one product from its conditions (variant included); overrides estimate
    variant_estimate: Callable[[SystemConfig, Mapping[str, Any]], Estimate] | None = None
    #: input name → the dataset name patterns (fnmatch) the stage reads of it; an input
    #: not named here is read whole (:mod:`~morfeo_calib.pipeline.holding`)
    input_datasets: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    #: how the validation gate judges this stage's products (every stage declares it:
    #: tests/unit/pipeline/test_gate_coverage.py)
    gate: GateCoverage | None = None

    def __post_init__(self) -> None:
        if not self.reads and not self.inputs:
            raise ValueError(f"stage {self.name!r} reads nothing: its key would be constant")
        unknown = sorted(set(self.input_datasets) - set(self.inputs))
        if unknown:
            raise ValueError(f"stage {self.name!r}: input_datasets names non-inputs {unknown}")

    def input_need(self, name: str) -> frozenset[str] | None:
        """The dataset patterns the stage reads of input ``name`` (``None``: all of it)."""
        patterns = self.input_datasets.get(name)
        return None if patterns is None else frozenset(patterns)

    def cost(self, cfg: SystemConfig, conditions: Mapping[str, Any]) -> Estimate:
        """The estimate of one product of this stage at ``conditions``."""
        if self.variant_estimate is not None:
            return self.variant_estimate(cfg, conditions)
        return self.estimate(cfg)

    @property
    def product(self) -> str:
        """Name of the product type the stage writes."""
        pt = self.product_type
        return pt.name if isinstance(pt, ProductType) else pt

    @property
    def spec(self) -> ProductType:
        """The product type (the declared one, else the registered one of that name)."""
        pt = self.product_type
        return pt if isinstance(pt, ProductType) else registry.get(pt)

    @property
    def schema_version(self) -> int:
        return self.spec.schema_version
