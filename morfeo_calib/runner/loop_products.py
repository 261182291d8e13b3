"""Typed readers of the products the closed loop runs (the runner's product layer).

:func:`load_products` reads exactly the products built for a configuration
(:class:`ProductKeys`: the build's manifest, else the pipeline's plan; never a lookup by
conditions) into :class:`LoopProducts` — the HO command matrix, the modal bases' M2C
blocks, the ``temporal_filters`` controllers (:class:`~morfeo_calib.runner.
masked_controller.ControllerSpec`), the POLC ``H`` and ``D_DM`` — with the LO loop's
(:class:`~morfeo_calib.runner.lo_loop.LOProducts`) and the Ref loop's
(:class:`~morfeo_calib.runner.truth_loop.TruthProducts`) products when the store holds
them. Every field is a plain array, a typed spec or a typed sub-product: the loop
(:mod:`morfeo_calib.runner.loop`) never sees a store.

The LO and Ref matrices of every validity pattern, the all-valid one included, are the
``multirate_lut`` entries — what the RTC applies — never the ``lo_reconstructor`` /
``ref_reconstructor`` copy of the all-valid one (those products give the combiner, the
DC weights and the Ref modes per layer); ``keys["multirate_lut/<loop>/<pattern>"]`` is
each entry's store key.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.multirate.lut import all_patterns
from morfeo_calib.products.product import Product
from morfeo_calib.products.store import CatalogEntry, Store
from morfeo_calib.runner.lo_loop import LOProducts, Pattern
from morfeo_calib.runner.masked_controller import ControllerSpec
from morfeo_calib.runner.truth_loop import TruthProducts, layer_embedding

__all__ = [
    "GATE_STAGES",
    "ControllerSpec",
    "LoopProducts",
    "ProductKeys",
    "load_lo_products",
    "load_products",
    "load_truth_products",
    "planned_keys",
]


@dataclass(frozen=True, eq=False)
class LoopProducts:
    """What the loop reads from the store: ``Mc``, the M2C blocks, the controllers."""

    mc: np.ndarray  # (n_dm_modes, n_lgs_slopes)
    m2c: dict[str, np.ndarray]  # DM name -> (n_actuators, n_modes), config order
    ho: ControllerSpec
    lo_tip_tilt: ControllerSpec | None = None
    law: str = "integrator"
    h: np.ndarray | None = None  # POLC H (n_dm_modes, n_dm_modes), law "polc"
    keys: dict[str, str] = field(default_factory=dict)
    d_dm: np.ndarray | None = None  # the products' D_DM (n_lgs_slopes, n_dm_modes)
    lo: LOProducts | None = None  # the LO loop's products, when the store holds them
    truth: TruthProducts | None = None  # the Ref loop's products, idem

    def m2c_blockdiag(self) -> np.ndarray:
        return sla.block_diag(*self.m2c.values())


#: The stages whose products the gate's nominal loop runs: the HO chain, the LO loop
#: (with its multirate look-up tables) and the Ref loop (their inputs come with them).
GATE_STAGES = (
    "command_matrix",
    "polc",
    "modal_bases",
    "temporal_filters",
    "lo_reconstructor",
    "ref_reconstructor",
    "multirate_lut",
)


def planned_keys(
    cfg: SystemConfig, store: Store, elevation_deg: float, node: dict | None = None
) -> dict:
    """Keys of the products the pipeline builds for ``cfg`` at ``elevation_deg`` (and the
    further HO node conditions ``node``, e.g. ``pfdm_rotation_deg`` of a schedule node).

    ``{(product, canonical conditions): key}`` — what :func:`load_products` loads when
    the build's manifest does not list a product, so that a store holding builds of
    several geometries (e.g. before and after a mis-registration update) yields the
    products of *this* one.
    """
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.canonical import canonical_json

    targets = [*GATE_STAGES, "degraded_command_matrix", "projection", "virtual_to_physical"]
    items = plan(
        cfg, default_graph(), store, targets, [{"elevation_deg": elevation_deg, **(node or {})}]
    )
    return {(it.stage.product, canonical_json(it.conditions)): it.key for it in items}


class ProductKeys:
    """The keys of the products built for ``cfg`` at one elevation.

    The build's manifest (:meth:`Store.manifest`, recorded for this configuration's
    SHA-256) first; what it does not list, or lists under a key the store lacks, from the
    pipeline's plan (:func:`planned_keys`, computed only then). Never a lookup by
    conditions: products built for another configuration are not loaded.
    """

    def __init__(
        self, cfg: SystemConfig, store: Store, elevation_deg: float, node: dict | None = None
    ):
        from morfeo_calib.config.loader import config_sha256

        self.cfg, self.store, self.elevation_deg = cfg, store, float(elevation_deg)
        self.node = dict(node or {})
        self.recorded = store.manifest(
            config_sha256(cfg), {"elevation_deg": self.elevation_deg, **self.node}
        )
        self._planned: dict | None = None

    def planned(self) -> dict:
        if self._planned is None:
            self._planned = planned_keys(self.cfg, self.store, self.elevation_deg, self.node)
        return self._planned

    def get(self, pair: tuple[str, str]) -> str | None:
        key = self.recorded.get(pair)
        if key is not None and self.store.has(key):
            return key
        return self.planned().get(pair)

    def missing(self) -> int:
        """How many of the planned products the store lacks."""
        return sum(not self.store.has(k) for k in set(self.planned().values()))


def _entry(store: Store, planned: ProductKeys, product: str, conditions: dict) -> CatalogEntry:
    """The catalog entry of ``cfg``'s ``product`` at ``conditions``, or
    ProductNotFoundError (exit 2) saying how many of the configuration's products are
    missing."""
    from morfeo_calib.products.canonical import canonical_json

    conds = canonical_json(conditions)
    key = planned.get((product, conds))
    if key is not None and store.has(key):
        return store.entry(key)
    if key is None:
        raise ProductNotFoundError(
            f"the pipeline plans no {product!r} product at {conds} for this configuration"
        )
    raise ProductNotFoundError(
        f"the store has no products for this configuration ({planned.missing()} missing, "
        f"e.g. {product!r} at {conds}): run build"
    )


def _ngs_lut(
    store: Store, planned: ProductKeys, loop: str, n: int, keys: dict
) -> tuple[dict[Pattern, np.ndarray], dict[Pattern, tuple[int, ...]], dict[Pattern, Product]]:
    """Every pattern of ``loop``'s ``multirate_lut``: (matrices, observed, products)."""
    mats: dict[Pattern, np.ndarray] = {}
    observed: dict[Pattern, tuple[int, ...]] = {}
    prods: dict[Pattern, Product] = {}
    for p in all_patterns(n):
        e = _entry(store, planned, "multirate_lut", {"loop": loop, "validity": list(p)})
        prod = store.read(e.key)
        mats[p] = np.asarray(prod.datasets["R"].data, dtype=float)
        observed[p] = tuple(int(k) for k in prod.datasets["observed"].data)
        prods[p] = prod
        keys[f"multirate_lut/{loop}/" + "".join("1" if v else "0" for v in p)] = e.key
    return mats, observed, prods


def load_lo_products(
    cfg: SystemConfig, store: Store, planned: ProductKeys, filters: Product
) -> LOProducts:
    """The LO loop's products (:mod:`~morfeo_calib.runner.lo_loop`); raises
    :class:`ProductNotFoundError` when the store lacks one."""
    sensors = tuple(w.name for w in cfg.wfs if w.kind == "lo")
    if not sensors:
        raise ProductNotFoundError("no LO WFS in the configuration")
    keys: dict[str, str] = {}
    lo = _entry(store, planned, "lo_reconstructor", {})
    keys["lo_reconstructor"] = lo.key
    prod = store.read(lo.key)
    # every pattern's matrix is the multirate_lut entry the RTC applies, the all-valid
    # one included (not the lo_reconstructor's copy of it)
    mats, observed, _ = _ngs_lut(store, planned, "lo", len(sensors), keys)
    if "lo_focus/num" not in filters.datasets:
        raise ProductNotFoundError("temporal_filters has no lo_focus controller")
    return LOProducts(
        sensors=sensors,
        matrices=mats,
        observed=observed,
        dc_weights=np.asarray(prod.datasets["dc_weights"].data, dtype=float),
        combiner={
            d.name: np.asarray(prod.datasets[f"combiner/{d.name}"].data, dtype=float)
            for d in cfg.dms
        },
        tip_tilt=ControllerSpec.from_product(filters, "lo_tip_tilt"),
        focus=ControllerSpec.from_product(filters, "lo_focus"),
        tracking_gain=_tracking_gain(cfg, filters),
        keys=keys,
    )


def _tracking_gain(cfg: SystemConfig, filters: Product) -> float:
    """g_track of ``temporal_filters`` (older products: the configuration's)."""
    d = filters.datasets.get("lo_tip_tilt/tracking_gain")
    return float(cfg.loops.lo.tracking_gain if d is None else d.data)


def load_truth_products(
    cfg: SystemConfig, store: Store, planned: ProductKeys, filters: Product
) -> TruthProducts:
    """The Ref loop's products (:mod:`~morfeo_calib.runner.truth_loop`); raises
    :class:`ProductNotFoundError` when the store lacks one."""
    from morfeo_calib.projection.stage import pi_block

    sensors = tuple(w.name for w in cfg.wfs if w.kind == "ref")
    if not sensors:
        raise ProductNotFoundError("no Ref WFS in the configuration")
    if "ref/num" not in filters.datasets:
        raise ProductNotFoundError("temporal_filters has no ref controller")
    keys: dict[str, str] = {}
    ref = _entry(store, planned, "ref_reconstructor", {})
    pe = _entry(store, planned, "projection", {})
    keys.update(ref_reconstructor=ref.key, projection=pe.key)
    prod = store.read(ref.key)
    p = np.asarray(store.read(pe.key).datasets["P"].data, dtype=float)
    try:
        ve = _entry(store, planned, "virtual_to_physical", {})
        pi = pi_block(cfg, store.read(ve.key))
        keys["virtual_to_physical"] = ve.key
    except ProductNotFoundError:
        pi = None  # the command matrix was then built without Π as well
    if pi is not None:
        p = pi @ p
    counts = [int(n) for n in prod.datasets["modes_per_layer"].data]
    e = layer_embedding(counts, [layer.n_modes for layer in cfg.reconstruction])
    # the multirate_lut entries, the all-valid one included (module docstring)
    mats, observed, _ = _ngs_lut(store, planned, "ref", len(sensors), keys)
    return TruthProducts(
        sensors=sensors,
        matrices=mats,
        observed=observed,
        to_dm=p @ e,
        controller=ControllerSpec.from_product(filters, "ref"),
        keys=keys,
    )


def load_products(
    cfg: SystemConfig,
    store: Store,
    elevation_deg: float,
    lgs_validity: list[bool] | None = None,
    *,
    ngs_loops: bool = True,
    node: dict | None = None,
) -> LoopProducts:
    """Look the loop's products up in ``store`` (``command_matrix`` at ``elevation_deg``).

    Exactly the products built for ``cfg`` are loaded (:class:`ProductKeys`: the build's
    manifest, else the pipeline's plan); a store that lacks them is refused
    (ProductNotFoundError: "the store has no products for this configuration (N
    missing): run build").

    ``lgs_validity`` selects a degraded command matrix (one or two LGS missing), whose
    product carries its own POLC matrix ``H``.

    ``ngs_loops``: also load the LO loop's (:func:`load_lo_products`) and the Ref loop's
    (:func:`load_truth_products`) products; each set is left ``None`` when the store
    lacks one of its products (the runner then falls back to its own tip-tilt loop, and
    runs no Ref loop).

    ``node``: further HO conditions of the command and POLC matrices (a schedule node's
    ``pfdm_rotation_deg``).
    """
    ho_node = {"elevation_deg": float(elevation_deg), **(node or {})}
    conds: dict = dict(ho_node)
    if lgs_validity is not None:
        conds["lgs_validity"] = [bool(v) for v in lgs_validity]
    planned = ProductKeys(cfg, store, float(elevation_deg), node)
    cm = _entry(store, planned, "command_matrix", conds)
    mb = _entry(store, planned, "modal_basis", {})
    tf = _entry(store, planned, "temporal_filters", {})
    mc = store.read(cm.key)
    basis = store.read(mb.key)
    filters = store.read(tf.key)
    law = cfg.loops.ho.law
    h = None
    keys = {"command_matrix": cm.key, "modal_basis": mb.key, "temporal_filters": tf.key}
    if law == "polc" and "H" in mc.datasets:
        h = np.asarray(mc.datasets["H"].data, dtype=float)
    elif law == "polc":
        pe = _entry(store, planned, "polc", ho_node)
        h = np.asarray(store.read(pe.key).datasets["H"].data, dtype=float)
        keys["polc"] = pe.key
    d_dm = None
    if lgs_validity is None:  # the interaction the products assume, for the gate's check
        pe = _entry(store, planned, "polc", ho_node)
        d_dm = np.asarray(store.read(pe.key).datasets["D_DM"].data, dtype=float)
        keys["polc"] = pe.key
    lo_products = truth_products = None
    if ngs_loops:
        try:
            lo_products = load_lo_products(cfg, store, planned, filters)
            keys.update(lo_products.keys)
        except ProductNotFoundError:
            lo_products = None
        try:
            truth_products = load_truth_products(cfg, store, planned, filters)
            keys.update(truth_products.keys)
        except ProductNotFoundError:
            truth_products = None
    return LoopProducts(
        mc=np.asarray(mc.datasets["Mc"].data, dtype=float),
        m2c={d.name: np.asarray(basis.datasets[f"{d.name}/m2c"].data) for d in cfg.dms},
        ho=ControllerSpec.from_product(filters, "ho"),
        lo_tip_tilt=ControllerSpec.from_product(filters, "lo_tip_tilt"),
        law=law,
        h=h,
        keys=keys,
        d_dm=d_dm,
        lo=lo_products,
        truth=truth_products,
    )
