"""Closed HO loop of the products under test on the runner's independent physical model.

Every frame ``k`` (HO rate, ``t_k = k / rate``) the physical model
(:class:`~morfeo_calib.runner.physical_model.PhysicalModel`) measures the LGS WFS slopes
``s_k`` from its own screens and the DM shape applied at that frame (noise, inhibition
and sodium focus included). The products turn them into a DM-mode residual ``e_k``
(``command_matrix`` ``Mc``, F_TTF inside; the DM OPD *adds* to the atmosphere's, hence
the minus signs), by the configured ``loops.ho.law``:

* ``integrator``: ``e_k = −Mc·s_k``, so that the integrator below is
  ``c ← c − g·M2C·Mc·s``;
* ``polc`` (pseudo-open loop, the seed's law): ``e_k = −Mc·s_k − H·m_k^applied`` with
  ``H = I − P R D_DM`` of the ``polc`` product and ``m^applied`` the DM modes applied
  when ``s_k`` was measured. It is ``−Mc·(s_k − D_DM m^applied) − m^applied``: the
  pseudo-open-loop estimate minus what is applied, so that modes the LGSs cannot see
  (``Mc·D_DM ≈ 0``: the tip-tilt/focus/plate-scale family filtered by F_TTF) are not
  integrated without bound. With ``Mc·D_DM = I`` both laws are the same.

The controller of ``temporal_filters`` (``ho/num``, ``ho/den``, ``ho/gain_ramp``) maps
``e_k`` to the DM-mode command by the generic difference equation

    m_k = Σ_i b_i · g_{k−i} e_{k−i} − Σ_{j≥1} a_j m_{k−j}

(the product's convention: num/den in increasing powers of z⁻¹, den[0] = 1, the ramped
gain ``g`` multiplying the controller input; the integrator is ``num = [g], den = [1,
−1]``), so an IIR works too. The actuator commands are ``M2C_blockdiag · m``
(``modal_basis`` ``<DM>/m2c``, DMs in configuration order). The latency
``ho/delay_frames`` (≥ 1, fractional allowed) is a command delay line
(:class:`~morfeo_calib.control.filters.DelayLine`): for an integer delay ``m_k`` is
applied from frame ``k + delay`` on; for ``n + f`` the DM holds the mean
``(1 − f)·m_{k−n} + f·m_{k−n−1}`` during frame ``k`` — the plant is ``z^−delay`` exactly as
in the product's loop analysis (one rule: :func:`~morfeo_calib.control.transfer.delay_taps`).

While *every* LGS WFS is inhibited (no laser propagation) the HO controller is held
(:meth:`LinearController.hold`): the DM shape stays as it was — with the integrator law
the zero slopes would do the same, with POLC they would not (``−H·m`` is no estimate).
A partial inhibition feeds the inhibited WFSs' zero slopes through ``Mc``.

Tip-tilt and focus are filtered out of the LGS slopes by ``Mc``. The NGS loops, when
``ngs_tip_tilt`` is set:

* when the store holds the LO products (``lo_reconstructor``, the ``lo`` patterns of
  ``multirate_lut``; :attr:`LoopProducts.lo`), the LO loop *of the products*
  (:mod:`morfeo_calib.runner.lo_loop`): multirate LO WFS frames, the look-up table's
  reconstructor for each cycle's validity pattern, the ``lo_tip_tilt`` IIR through the
  multirate complementary filter for tip/tilt, ``lo_focus`` for focus and plate scale,
  the products' combiner to the DMs;
* otherwise (or with ``lo_loop=False``) the legacy tip-tilt loop of the runner's own: the
  LO WFS slopes → M4 tip/tilt (the first two M4 modes of ``modal_basis``) by the
  least-squares inverse of the LO response to those two modes *in the physical model* (a
  calibration of the runner's truth, not a product), with the ``lo_tip_tilt`` controller
  and delay of ``temporal_filters``, every LO WFS read every HO frame.

The Ref truth-sensing loop (:mod:`morfeo_calib.runner.truth_loop`, when the store holds
the ``ref`` patterns of ``multirate_lut`` and ``truth_loop`` is set) adds its modal offset
``r`` to the HO residual: ``e_k = −Mc·s_k − H·m_k^applied + r_k`` (POLC) or
``e_k = −Mc·(s_k − D_DM·r_k)`` (integrator). ``lgs_slope_bias`` [rad, the LGS slope
vector] is a static bias added to every LGS frame read (an LGS-path NCPA or sodium-profile
bias: seen by the LGS only). Science metrics are reported both total and with the
tip-tilt (least-squares plane of each direction's residual) removed.

Metrics (:class:`LoopResult`): time averages over the frames after ``settle_frames`` of
the residual variance per science direction (the WFE is the square root of that mean),
the K-band Maréchal Strehl of the averaged WFE, DM strokes (RMS and max per DM of the
applied commands over the averaging window), and stability indicators: command-norm and
residual growth (RMS over the last quarter of the averaging window / RMS over its first
quarter). A run
whose command leaves ``divergence_stroke_m`` or turns non-finite stops there and is
flagged ``diverged``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.control.filters import DelayLine
from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.multirate.lut import all_patterns
from morfeo_calib.products.store import Store
from morfeo_calib.runner.lo_loop import LOLoop, LOProducts
from morfeo_calib.runner.masked_controller import MaskedController
from morfeo_calib.runner.physical_model import PhysicalModel
from morfeo_calib.runner.science import marechal_strehl
from morfeo_calib.runner.truth_loop import TruthLoop, TruthProducts, layer_embedding

NM = 1e-9


#: The HO (and legacy tip-tilt) controller: the package's one difference-equation class
#: (:class:`~morfeo_calib.control.filters.DiscreteFilter` with the runner's constructor,
#: ``LinearController(num, den, n_channels, gain_ramp)``; ``hold()`` skips a frame).
LinearController = MaskedController


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """One loop of ``temporal_filters``: num, den, delay [frames], gain ramp, rate [Hz]."""

    num: np.ndarray
    den: np.ndarray
    delay_frames: float
    gain_ramp: np.ndarray
    rate_hz: float

    @classmethod
    def from_product(cls, product, loop: str) -> ControllerSpec:
        d = product.datasets
        return cls(
            num=np.asarray(d[f"{loop}/num"].data, dtype=float),
            den=np.asarray(d[f"{loop}/den"].data, dtype=float),
            delay_frames=float(d[f"{loop}/delay_frames"].data),
            gain_ramp=np.asarray(d[f"{loop}/gain_ramp"].data, dtype=float),
            rate_hz=float(d[f"{loop}/rate_hz"].data),
        )

    @property
    def delay(self) -> float:
        """Latency [frames of this loop], as the delay line applies it
        (:class:`~morfeo_calib.control.filters.DelayLine`: fractional, ≥ 1)."""
        return self.delay_frames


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


def _entry(store: Store, planned: ProductKeys, product: str, conditions: dict):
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


def _ngs_lut(store: Store, planned: ProductKeys, loop: str, n: int, keys: dict):
    """Every pattern of ``loop``'s ``multirate_lut``: (matrices, observed, products)."""
    mats, observed, prods = {}, {}, {}
    for p in all_patterns(n):
        e = _entry(store, planned, "multirate_lut", {"loop": loop, "validity": list(p)})
        prod = store.read(e.key)
        mats[p] = np.asarray(prod.datasets["R"].data, dtype=float)
        observed[p] = tuple(int(k) for k in prod.datasets["observed"].data)
        prods[p] = prod
        keys[f"multirate_lut/{loop}/" + "".join("1" if v else "0" for v in p)] = e.key
    return mats, observed, prods


def load_lo_products(cfg: SystemConfig, store: Store, planned: ProductKeys, filters) -> LOProducts:
    """The LO loop's products (:mod:`~morfeo_calib.runner.lo_loop`); raises
    :class:`ProductNotFoundError` when the store lacks one."""
    sensors = tuple(w.name for w in cfg.wfs if w.kind == "lo")
    if not sensors:
        raise ProductNotFoundError("no LO WFS in the configuration")
    keys: dict[str, str] = {}
    lo = _entry(store, planned, "lo_reconstructor", {})
    keys["lo_reconstructor"] = lo.key
    prod = store.read(lo.key)
    mats, observed, _ = _ngs_lut(store, planned, "lo", len(sensors), keys)
    full = (True,) * len(sensors)
    mats[full] = np.asarray(prod.datasets["R"].data, dtype=float)
    observed[full] = tuple(int(k) for k in prod.datasets["observed"].data)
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


def _tracking_gain(cfg: SystemConfig, filters) -> float:
    """g_track of ``temporal_filters`` (older products: the configuration's)."""
    d = filters.datasets.get("lo_tip_tilt/tracking_gain")
    return float(cfg.loops.lo.tracking_gain if d is None else d.data)


def load_truth_products(
    cfg: SystemConfig, store: Store, planned: ProductKeys, filters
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
    mats, observed, _ = _ngs_lut(store, planned, "ref", len(sensors), keys)
    full = (True,) * len(sensors)
    mats[full] = np.asarray(prod.datasets["R"].data, dtype=float)
    observed[full] = tuple(int(k) for k in prod.datasets["observed"].data)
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


@dataclass(frozen=True, eq=False)
class LoopResult:
    """Outcome of :func:`run_loop` (module docstring); WFEs in nm, strokes in nm."""

    labels: tuple[str, ...]
    theta_arcsec: np.ndarray  # (n_dir, 2)
    in_field: np.ndarray
    wfe_nm: np.ndarray  # closed loop, time-averaged, per direction
    wfe_tt_removed_nm: np.ndarray
    open_loop_wfe_nm: np.ndarray
    open_loop_wfe_tt_removed_nm: np.ndarray
    strehl: np.ndarray  # K band, of wfe_nm
    strehl_tt_removed: np.ndarray
    stroke_rms_nm: dict[str, float]
    stroke_max_nm: dict[str, float]
    command_growth: float
    residual_growth: float
    diverged: bool
    frames_run: int
    settle_frames: int
    time_s: np.ndarray  # science sample times
    field_wfe_tt_removed_nm_series: np.ndarray  # mean over field directions, per sample
    command_norm_series: np.ndarray  # per frame, ‖c‖ [m]
    final_commands: np.ndarray | None = None  # actuators applied at the last frame [m]
    ngs: dict = field(default_factory=dict)  # which NGS loops ran, LUT pattern counts
    #: HO modal residual ``e`` [m RMS of DM mode] per frame after settling (frame, mode):
    #: what the HO controller integrates (POLC: the pseudo-open-loop estimate minus the
    #: applied command), for the modal PSDs of the report.
    modal_residual_series: np.ndarray | None = None
    rate_hz: float = 0.0
    dm_modes: dict[str, slice] = field(default_factory=dict)  # columns of each DM's modes

    def field_mean(self, values: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.asarray(values)[self.in_field] ** 2)))

    @property
    def tip_tilt_nm(self) -> np.ndarray:
        """Closed-loop tip-tilt (plane) part of the WFE per direction [nm] (inf if diverged)."""
        return _quadrature_difference(self.wfe_nm, self.wfe_tt_removed_nm)

    @property
    def open_loop_tip_tilt_nm(self) -> np.ndarray:
        """Open-loop tip-tilt part of the WFE per direction [nm]."""
        return _quadrature_difference(self.open_loop_wfe_nm, self.open_loop_wfe_tt_removed_nm)


def _quadrature_difference(total: np.ndarray, part: np.ndarray) -> np.ndarray:
    """``sqrt(total² − part²)`` (≥ 0), inf where ``total`` is not finite."""
    total, part = np.asarray(total, float), np.asarray(part, float)
    with np.errstate(invalid="ignore"):
        d = np.sqrt(np.maximum(total**2 - part**2, 0.0))
    return np.where(np.isfinite(total), d, np.inf)


def lo_tip_tilt_reconstructor(
    pm: PhysicalModel, m2c_m4: np.ndarray, dm_name: str
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """LO WFS names, the (2, n_lo_slopes) least-squares inverse of the LO response to the
    first two modes of ``dm_name`` in the physical model, and those modes' actuator
    vectors (n_actuators, 2)."""
    names = [s.name for s in pm.wfs if s.kind == "lo"]
    zero = [np.zeros_like(w) for w in pm.layer_opd(0.0)]
    cols = pm.command_slices[dm_name]
    resp = []
    for j in range(2):
        c = np.zeros(pm.n_commands)
        c[cols] = m2c_m4[:, j] * 1e-7
        g = pm.geometric_slopes(0.0, c, zero)
        resp.append(np.concatenate([g[pm.slope_slices[n]] for n in names]) / 1e-7)
    d = np.column_stack(resp)
    return names, np.linalg.pinv(d), m2c_m4[:, :2]


def _tt_plane_cov(pm: PhysicalModel) -> np.ndarray:
    p = pm.science_pupil
    return np.cov(np.vstack([p.x, p.y]), bias=True)


def run_loop(
    pm: PhysicalModel,
    products: LoopProducts,
    steps: int,
    *,
    settle_frames: int | None = None,
    science_every: int = 2,
    open_loop_every: int = 10,
    ngs_tip_tilt: bool = True,
    divergence_stroke_m: float = 1e-4,
    frozen: bool = False,
    on_frame=None,
    lo_loop: bool = True,
    truth_loop: bool = True,
    lgs_slope_bias: np.ndarray | None = None,
    probe=None,
    on_measurement=None,
    lgs_disturbance=None,
    geometric_bias: np.ndarray | None = None,
    modal_offset: np.ndarray | None = None,
    on_science=None,
) -> LoopResult:
    """Run the closed loop for ``steps`` frames (module docstring).

    ``settle_frames`` defaults to the gain-ramp length plus ``steps // 4`` capped at half
    the run. Science metrics are sampled every ``science_every`` frames after settling
    and the open-loop reference every ``open_loop_every`` frames over the same window.
    ``frozen`` holds the atmosphere at ``t = 0`` (a static screen: the loop converges to
    the fitting, tomography and aliasing error alone, without temporal error).
    ``on_frame(k, commands)`` is called after each frame's update with the HO actuator
    commands ``M2C·m_k`` just computed (the LO loop's commands excluded; the Ref offset,
    which enters the HO residual, included).

    ``ngs_tip_tilt=False`` runs no LO correction at all; ``lo_loop`` selects the LO loop of
    the products when ``products.lo`` is set (else the legacy runner tip-tilt loop);
    ``truth_loop`` runs the Ref loop when ``products.truth`` is set; ``lgs_slope_bias``
    (rad, one value per LGS slope, config order) is added to every LGS frame of a
    non-inhibited WFS. A ``frozen`` run may exceed the screens' duration.

    ``probe(k)`` (actuator strokes [m], all DMs) is added to the DM commands during frame
    ``k`` without the controllers knowing (a calibration signal injected at the DMs, e.g.
    SPRINT's sinusoidal probes); ``on_measurement(k, s)`` receives each frame's LGS slopes
    (rad, config order) — the telemetry of such a run.

    ``lgs_disturbance(k)`` is called before frame ``k``'s LGS read: it may change the
    model's LGS state (e.g. each LGS's sodium altitude error) and returns ``None`` or a
    slope vector [rad, the LGS slopes] added to the frame of every non-inhibited LGS WFS
    (what the LGS alone see: uplink tip-tilt jitter; the science path does not).

    ``geometric_bias`` (rad, every WFS's slopes, config order) is added to the geometric
    slopes of every frame (static NCPA seen by the sensors, :mod:`~morfeo_calib.runner.
    ncpa_truth`); ``modal_offset`` (m, DM modes) is a static modal offset of the HO loop
    added to the Ref loop's (the NCPA preset from which the Ref integrator starts).

    ``on_science(k, t, commands)`` receives, at each science sample, the actuator strokes
    [m, all DMs] acting on the science path (what the residual is evaluated with): with
    the screens a function of time alone, two runs on one model differ in their science
    residual by exactly the DM shape of the difference of these commands.
    """
    cfg = pm.cfg
    if steps < 8:
        raise ValueError("the loop needs at least 8 frames")
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    n_lgs = sum(pm.slope_slices[n].stop - pm.slope_slices[n].start for n in lgs)
    if products.mc.shape[1] != n_lgs:
        raise ValueError(f"Mc has {products.mc.shape[1]} slope columns, the LGS WFSs {n_lgs}")
    for d in pm.dms:
        m = products.m2c[d.name]
        if m.shape[0] != d.n_actuators:
            raise ValueError(f"{d.name}/m2c has {m.shape[0]} actuators, the DM {d.n_actuators}")
    b = products.m2c_blockdiag()  # (n_actuators, n_dm_modes)
    if b.shape[1] != products.mc.shape[0]:
        raise ValueError(f"Mc has {products.mc.shape[0]} DM modes, the modal bases {b.shape[1]}")
    n_modes = b.shape[1]
    if products.law not in ("integrator", "polc"):
        raise ValueError(f"unknown HO control law {products.law!r}")
    polc = products.law == "polc"
    if polc and (products.h is None or products.h.shape != (n_modes, n_modes)):
        raise ValueError(f"the POLC law needs H of shape ({n_modes}, {n_modes})")
    rate = products.ho.rate_hz
    dt = 1.0 / rate
    if not frozen and steps * dt > pm.options.duration_s + 1e-12:
        raise ValueError(
            f"{steps} frames at {rate:g} Hz exceed the screens' duration "
            f"{pm.options.duration_s:g} s (RunnerOptions.duration_s)"
        )
    if settle_frames is None:
        settle_frames = min(products.ho.gain_ramp.size + steps // 4, steps // 2)
    settle_frames = int(settle_frames)
    ho = LinearController(products.ho.num, products.ho.den, n_modes, products.ho.gain_ramp)
    fifo = DelayLine(products.ho.delay_frames, n_modes)

    lo_on = bool(ngs_tip_tilt and lo_loop and products.lo is not None)
    lo = LOLoop(pm, products.lo, rate) if lo_on else None
    tt_on = bool(ngs_tip_tilt and not lo_on and products.lo_tip_tilt is not None and cfg.dms)
    truth_on = bool(truth_loop and products.truth is not None)
    if truth_on and not polc and products.d_dm is None:
        truth_on = False  # the integrator law needs D_DM for the Ref offset's slopes
    truth = TruthLoop(pm, products.truth, rate) if truth_on else None
    r_off = np.zeros(n_modes)
    preset = np.zeros(n_modes) if modal_offset is None else np.ravel(modal_offset).astype(float)
    if preset.size != n_modes:
        raise ValueError(f"modal_offset has {preset.size} values, the DM modes {n_modes}")
    if modal_offset is not None and not polc and products.d_dm is None:
        raise ValueError("a modal offset with the integrator law needs the products' D_DM")
    offset_on = truth_on or modal_offset is not None
    if geometric_bias is not None and np.shape(geometric_bias) != (pm.n_slopes,):
        raise ValueError(f"geometric_bias must have {pm.n_slopes} values")
    if truth_on and products.truth.to_dm.shape[0] != n_modes:
        raise ValueError(f"the Ref offset has {products.truth.to_dm.shape[0]} DM modes")
    bias = None
    lgs_rows = [(n, pm.slope_slices[n].stop - pm.slope_slices[n].start) for n in lgs]
    if lgs_slope_bias is not None:
        bias = np.asarray(lgs_slope_bias, dtype=float).ravel()
        if bias.size != n_lgs:
            raise ValueError(f"lgs_slope_bias has {bias.size} values, the LGS slopes {n_lgs}")
    if tt_on:
        tt_dm = cfg.dms[0].name
        lo_names, r_tt, tt_vec = lo_tip_tilt_reconstructor(pm, products.m2c[tt_dm], tt_dm)
        spec = products.lo_tip_tilt
        tt_ctl = LinearController(spec.num, spec.den, 2, spec.gain_ramp)
        tt_fifo = DelayLine(spec.delay_frames, 2)
        tt_cols = pm.command_slices[tt_dm]
    cov = _tt_plane_cov(pm)

    n_dir = len(pm.directions)
    applied = np.zeros(pm.n_commands)
    applied_m = np.zeros(n_modes)
    acc = np.zeros(n_dir)
    acc_tt = np.zeros(n_dir)
    acc_ol = np.zeros(n_dir)
    acc_ol_tt = np.zeros(n_dir)
    n_sci = n_ol = 0
    times, field_series = [], []
    cnorm = []
    modal_series: list[np.ndarray] = []
    stroke_acc = {d.name: 0.0 for d in pm.dms}
    stroke_max = {d.name: 0.0 for d in pm.dms}
    n_stroke = 0
    diverged = False
    frames_run = 0

    def tt_removed_var(res) -> np.ndarray:
        t = res.tip_tilt_rad
        plane = np.einsum("dk,kl,dl->d", t, cov, t)
        return np.maximum(res.wfe_m**2 - plane, 0.0)

    opd_frozen = pm.layer_opd(0.0) if frozen else None
    for k in range(steps):
        t = 0.0 if frozen else k * dt
        opd = opd_frozen if frozen else pm.layer_opd(t)
        on_dm = applied if probe is None else applied + probe(k)
        geo = pm.geometric_slopes(t, on_dm, opd)
        if geometric_bias is not None:
            geo = geo + geometric_bias
        extra = None if lgs_disturbance is None else lgs_disturbance(k)
        s = pm.read(geo, wfs_names=lgs)
        if bias is not None or extra is not None:
            live = np.repeat([not pm.wfs_by_name(n).inhibited for n, _ in lgs_rows],
                             [size for _, size in lgs_rows])  # fmt: skip
            if bias is not None:
                s = s + np.where(live, bias, 0.0)
            if extra is not None:
                s = s + np.where(live, np.asarray(extra, dtype=float).ravel(), 0.0)
        if on_measurement is not None:
            on_measurement(k, s)
        if all(pm.wfs_by_name(n).inhibited for n in lgs):
            m = ho.hold()  # no LGS measurement this frame: the HO command is held
            e = np.zeros(n_modes)
        else:
            if offset_on and not polc:
                e = -(products.mc @ (s - products.d_dm @ (r_off + preset)))
            else:
                e = -(products.mc @ s)
            if polc:
                e -= products.h @ applied_m
                if offset_on:
                    e += r_off + preset
            m = ho.step(e)
        # The delay line: what acts during the next frame (plant z^-delay, the one
        # delay rule of control.transfer.delay_taps, fractional delays included).
        nxt_m = fifo.push(m)
        c = b @ m
        nxt = b @ nxt_m
        if tt_on:
            lo_s = pm.read(geo, wfs_names=lo_names)
            nxt[tt_cols] += tt_vec @ tt_fifo.push(tt_ctl.step(-(r_tt @ lo_s)))
        if lo_on:
            nxt = nxt + lo.step(geo)
        if truth_on:
            r_off = truth.step(geo)
        frames_run = k + 1
        if k >= settle_frames:
            modal_series.append(e)
        cnorm.append(float(np.linalg.norm(c)))
        if on_frame is not None:
            on_frame(k, c)
        if not np.all(np.isfinite(nxt)) or np.max(np.abs(nxt)) > divergence_stroke_m:
            diverged = True
            break
        if k >= settle_frames and (k - settle_frames) % science_every == 0:
            res = pm.science(t, on_dm, opd)
            if on_science is not None:
                on_science(k, t, on_dm)
            acc += res.wfe_m**2
            v_tt = tt_removed_var(res)
            acc_tt += v_tt
            n_sci += 1
            times.append(t)
            field_series.append(float(np.sqrt(np.mean(v_tt[pm.directions.in_field]))))
            for d in pm.dms:
                x = applied[pm.command_slices[d.name]]
                stroke_acc[d.name] += float(np.mean(x**2))
                stroke_max[d.name] = max(stroke_max[d.name], float(np.max(np.abs(x))))
            n_stroke += 1
        if k >= settle_frames and (k - settle_frames) % open_loop_every == 0:
            ol = pm.science(t, None, opd)
            acc_ol += ol.wfe_m**2
            acc_ol_tt += tt_removed_var(ol)
            n_ol += 1
        applied = nxt
        applied_m = nxt_m
    ngs = {"lo_loop": "products" if lo_on else ("runner_tip_tilt" if tt_on else "off"),
           "truth_loop": truth_on}  # fmt: skip
    if lo_on:
        ngs["lo_patterns"] = {_pattern_label(p): n for p, n in lo.pattern_counts.items()}
    if truth_on:
        ngs["ref_patterns"] = {_pattern_label(p): n for p, n in truth.pattern_counts.items()}
        ngs["ref_offset_rms_m"] = float(np.sqrt(np.mean(r_off**2)))

    inf = np.full(n_dir, math.inf)
    if diverged or n_sci == 0:
        wfe = wfe_tt = inf
        stroke_rms = {d: math.inf for d in stroke_acc}
        stroke_mx = {d: math.inf for d in stroke_acc}
        growth = res_growth = math.inf
    else:
        wfe = np.sqrt(acc / n_sci) / NM
        wfe_tt = np.sqrt(acc_tt / n_sci) / NM
        stroke_rms = {d: math.sqrt(v / n_stroke) / NM for d, v in stroke_acc.items()}
        stroke_mx = {d: v / NM for d, v in stroke_max.items()}
        growth = _quarter_growth(np.asarray(cnorm[settle_frames:]))
        res_growth = _quarter_growth(np.asarray(field_series))
    ol = np.sqrt(acc_ol / n_ol) / NM if n_ol else inf
    ol_tt = np.sqrt(acc_ol_tt / n_ol) / NM if n_ol else inf
    lam = pm.options.science_wavelength_m
    return LoopResult(
        labels=pm.directions.labels,
        theta_arcsec=pm.directions.theta / (math.pi / 180 / 3600),
        in_field=pm.directions.in_field.copy(),
        wfe_nm=wfe,
        wfe_tt_removed_nm=wfe_tt,
        open_loop_wfe_nm=ol,
        open_loop_wfe_tt_removed_nm=ol_tt,
        strehl=marechal_strehl(wfe * NM, lam),
        strehl_tt_removed=marechal_strehl(wfe_tt * NM, lam),
        stroke_rms_nm=stroke_rms,
        stroke_max_nm=stroke_mx,
        command_growth=growth,
        residual_growth=res_growth,
        diverged=diverged,
        frames_run=frames_run,
        settle_frames=settle_frames,
        time_s=np.asarray(times),
        field_wfe_tt_removed_nm_series=np.asarray(field_series) / NM,
        command_norm_series=np.asarray(cnorm),
        final_commands=applied.copy(),
        ngs=ngs,
        modal_residual_series=np.asarray(modal_series).reshape(-1, n_modes),
        rate_hz=float(rate),
        dm_modes=_mode_slices(products),
    )


def _mode_slices(products: LoopProducts) -> dict[str, slice]:
    out, start = {}, 0
    for name, m in products.m2c.items():
        out[name] = slice(start, start + m.shape[1])
        start += m.shape[1]
    return out


def _pattern_label(p) -> str:
    return "".join("1" if v else "0" for v in p)


def _quarter_growth(x: np.ndarray) -> float:
    """RMS of the last quarter of ``x`` over the RMS of its first quarter."""
    n = x.size // 4
    if n == 0:
        return math.inf
    first = math.sqrt(float(np.mean(x[:n] ** 2)))
    last = math.sqrt(float(np.mean(x[-n:] ** 2)))
    if first == 0.0:
        return 1.0 if last == 0.0 else math.inf
    return last / first
