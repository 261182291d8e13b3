"""Algebraic checks of a product set, run by the gate *before* its closed loop.

Each check is a pure function of arrays and returns named
:class:`~morfeo_calib.runner.checks.GateCheck` verdicts (value, threshold, margin);
:func:`algebraic_checks` runs them all on a :class:`ProductSet` (loaded from the store
by product and dataset name, :func:`load_product_set`) against the runner's own
:class:`~morfeo_calib.runner.physical_model.PhysicalModel`. The runner's truth is the
reference wherever a product claims a physical fact: its own DM → slope interaction,
its own sampled tip/tilt/focus slope signatures, the configuration's plant.

Every check lists the store keys of the products it read (``GateCheck.products``, the
gate's coverage report: :mod:`~morfeo_calib.runner.coverage`).

Checks (name: what, threshold of :class:`AlgebraicThresholds`):

* ``shapes`` are verified first (:func:`check_shapes`): a dataset of the wrong shape is a
  product integrity error (:class:`~morfeo_calib.errors.ProductIntegrityError`, exit 3)
  naming the product, its key and the dataset, not a verdict.
* ``mc_factors``: ``‖Mc − Π P R F_TTF‖_F / ‖Mc‖_F`` from the command matrix's own input
  products (``reconstructor`` R, ``projection`` P, ``virtual_to_physical`` Π and the
  LGS centroids of ``layer_interaction`` for ``F_TTF = I − U Uᵀ``, ``U`` an orthonormal
  basis of the tip, tilt and focus signatures built here) — ≤ 1e-6 (1e-4 for a
  reconstructor stored in float32, recomputed in its own precision).
* ``polc_h_consistent``: ``‖H − (I − Mc D_DM)‖_F / ‖Mc D_DM‖_F`` — ≤ 1e-6 (with this
  ``H`` the POLC residual is ``−Mc (s − D_DM m) − m``, exactly the pseudo-open loop).
* ``dm_interaction_<DM>``: the products' ``D_DM`` against the runner's own noise-free
  measurement of the same DM modes (:func:`dm_interaction_mismatch`), extrapolated to
  zero pixel size from the runner's sampling and a twice finer one
  (:func:`runner_dm_mode_response`) — ≤ 0.06.
* ``dm_interaction_modes_<DM>``: the same, mode by mode, the largest — ≤ 0.15 (correct
  mini products: 0.0073 on M4's worst mode, 0.0034 / 0.0017 on DM2 / DM1 at 30°–85°,
  0.057 / 0.018 / 0.009 before the extrapolation; M4's tip and tilt columns of M2C
  swapped: 1.41, while the whole-DM ratio stays small).
* ``mc_ttf_blind_<LGS>``: the largest of ``‖Mc a‖ / (‖Mc‖₂ ‖a‖)`` over the runner's own
  slope signatures ``a`` of tip, tilt and focus at that LGS WFS (the sampled gradient of
  ``x``, ``y``, ``r²/2`` through its SH model; uplink jitter and sodium altitude are
  seen by one LGS only and must not reach the DMs) — ≤ 5e-3. Correct mini products:
  ≤ 3e-4 (the focus of the runner's lit-area sampling vs the centroids); ``Mc``
  without ``F_TTF``: 0.04 – 0.08.
* ``temporal_filters_<loop>_rate`` / ``_delay``: the product's claim of its plant
  (``<loop>/rate_hz``, ``<loop>/delay_frames``) against the configuration's loop —
  relative difference ≤ 1e-9. The runner never uses the claim: its loops run at the
  configuration's rate and delay.
* ``temporal_filters_<loop>_response``: the product's controller ``num/den`` against the
  configuration's controller (integrator ``g/(1 − leak z⁻¹)`` or IIR
  ``g Π(z − zᵢ)/Π(z − pᵢ)``, evaluated here) on 64 frequencies in (0, Nyquist]: the
  largest relative difference — ≤ 1e-6.
* ``temporal_filters_<loop>_ramp``: the gain ramp must rise from ≥ 0 to 1 and stay
  within [0, 1]: the largest deviation from that — ≤ 1e-9.
* ``temporal_filters_<loop>_stability``: spectral radius of the loop closed on the
  *configuration's* plant ``z^−d`` (``d`` the configured delay, a fractional one
  interpolated as the runner's delay line and the analysis apply it:
  :func:`closed_loop_radius`), unit plant gain — < 1 (≤ 1 − 1e-9).
* ``temporal_filters_<loop>_ramp_peak``: the stored closure ramp must not worsen the
  closure transient: the peak correction of a unit step disturbance present at closure,
  ramped over abrupt, minus 1 (:func:`ramp_peak_excess`, the loop closed by the runner's
  own filter and delay line as the runner closes it) — ≤ 1e-9. A linear 100-frame ramp
  on the LO tip-tilt IIR gives +2.5 % (1.333 over 1.300) and fails.
* ``lo_lut_<pattern>`` (one per LO validity pattern, each the ``multirate_lut`` entry
  the RTC applies, the all-valid one included): with ``G = R_p D_lo``, ``D_lo`` the
  runner's own noise-free LO WFS response to the products' combiner columns (slopes of
  the pattern's sensors, zero elsewhere), the largest of ``|G_ii − 1|`` over the
  observed, controlled modes and of the tip/tilt cross-talk ``|G_01|, |G_10|`` (the LO
  modes have different units: only the diagonal and the tip/tilt block are unit-free)
  — ≤ 0.25. Correct mini products:
  0.015 – 0.11 (the plate-scale modes, 10 % apart between the products' LO model and the
  runner's); a tip/tilt swap: 1.0; a sign: 2; ×3: 2; two patterns swapped: ≥ 0.5.
* ``ref_lut_<pattern>_gain`` / ``_sign``: ``G_p = (R_p D_ref Π P E)[o, o]`` (the Ref
  offset's DM modes seen by the runner's Ref WFS, back through the pattern's
  reconstructor, on the observed modes ``o``): ``|mean diag G − 1|`` ≤ 0.25 and the
  smallest real part of its eigenvalues ≥ 0.1. The Ref integrator is
  ``x ← x − g G_p x`` per Ref frame, so these are the loop's gain and sign (its time
  constant is ``1/(g f λ)``), what a 17 s loop cannot show in a 0.8 s run. Correct mini
  products: gains 0.0002 – 0.045, eigenvalues ≥ 0.27; a sign flip: −1.2; ×3: 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla

from morfeo_calib.config.models import Integrator, SystemConfig
from morfeo_calib.control.adapters import configured_loops, lo_multirate, lo_tip_tilt_transfer
from morfeo_calib.control.analysis import closed_loop_radius as analysis_radius
from morfeo_calib.control.ramp import step_peaks
from morfeo_calib.control.transfer import TransferFunction
from morfeo_calib.errors import ProductIntegrityError, ProductNotFoundError
from morfeo_calib.runner.checks import GateCheck, check
from morfeo_calib.runner.physical_model import PhysicalModel
from morfeo_calib.tomography.ttf import TTFFilter

#: Rows of ``Mc`` recomputed at once by :func:`mc_factor_error`.
ROW_BLOCK = 512
#: The loops of ``temporal_filters`` and the configuration loop/controller of each.
FILTER_LOOPS = ("ho", "lo_tip_tilt", "lo_focus", "ref")


@dataclass(frozen=True)
class AlgebraicThresholds:
    """Limits of the algebraic checks (module docstring)."""

    max_mc_factor_error: float = 1e-6
    max_mc_factor_error_float32: float = 1e-4
    max_h_error: float = 1e-6
    max_dm_interaction_mismatch: float = 0.06
    max_dm_mode_mismatch: float = 0.15
    max_ttf_leak: float = 5e-3
    max_plant_claim_error: float = 1e-9
    max_filter_response_error: float = 1e-6
    max_ramp_error: float = 1e-9
    max_ramp_peak_excess: float = 1e-9
    max_closed_loop_radius: float = 1.0 - 1e-9
    max_lo_closure_error: float = 0.25
    max_ref_gain_error: float = 0.25
    min_ref_eigenvalue: float = 0.1


@dataclass(frozen=True, eq=False)
class Filter:
    """One loop of ``temporal_filters`` as stored (its claims included)."""

    num: np.ndarray
    den: np.ndarray
    gain_ramp: np.ndarray
    rate_hz: float
    delay_frames: float


@dataclass(frozen=True, eq=False)
class ProductSet:
    """The arrays the algebraic checks read, by product; ``keys[product]`` its store key.

    ``None`` fields: the store holds no such product (its checks are not run; the HO
    chain's products are required).
    """

    mc: np.ndarray
    h: np.ndarray | None
    d_dm: np.ndarray
    r: np.ndarray
    p: np.ndarray
    pi: np.ndarray | None
    lgs_centroids: dict[str, np.ndarray]
    m2c: dict[str, np.ndarray]
    filters: dict[str, Filter]
    lo_matrices: dict[tuple[bool, ...], np.ndarray] | None = None
    lo_observed: dict[tuple[bool, ...], tuple[int, ...]] | None = None
    lo_combiner: dict[str, np.ndarray] | None = None
    ref_matrices: dict[tuple[bool, ...], np.ndarray] | None = None
    ref_observed: dict[tuple[bool, ...], tuple[int, ...]] | None = None
    ref_to_dm: np.ndarray | None = None
    keys: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # each loop's fields come from one product pair: all present or all absent
        for group in (
            ("lo_matrices", "lo_observed", "lo_combiner"),
            ("ref_matrices", "ref_observed", "ref_to_dm"),
        ):
            given = [getattr(self, n) is not None for n in group]
            if any(given) and not all(given):
                raise ValueError(f"ProductSet: {', '.join(group)} are given together or not at all")


# --------------------------------------------------------------------------- loading


def _array(prod, product: str, name: str, *, stored_dtype: bool = False) -> np.ndarray:
    try:
        data = prod.datasets[name].data
        if stored_dtype and np.asarray(data).dtype in (np.float32, np.float64):
            return np.asarray(data)  # R at full scale: 5 GB in float32, 10 in float64
        return np.asarray(data, dtype=float)
    except KeyError:
        raise ProductIntegrityError(
            f"product {product} (key {prod.key}) has no dataset {name!r}"
        ) from None


def load_product_set(cfg: SystemConfig, store, elevation_deg: float, loop_products) -> ProductSet:
    """The product set of the gate's loop (``loop_products``, a
    :class:`~morfeo_calib.runner.loop.LoopProducts`) with the factors of its command
    matrix: the ``command_matrix``'s recorded inputs (reconstructor, projection,
    virtual_to_physical, layer_interaction), read by product and dataset name."""
    keys = dict(loop_products.keys)
    cm = store.read(keys["command_matrix"], only=())  # its recorded inputs: no payload

    def inp(name: str, only=None):
        key = cm.inputs.get(name)
        if key is None:
            raise ProductIntegrityError(
                f"product command_matrix (key {cm.key}) records no input {name!r}"
            )
        try:
            prod = store.read(key, only=only)
        except ProductNotFoundError as exc:
            raise ProductIntegrityError(
                f"product command_matrix (key {cm.key}): its input {name} ({key}) is not in "
                f"the store ({exc})"
            ) from None
        keys[name] = key
        return prod

    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    rec = inp("reconstructor", ("R",))
    proj, v2p = inp("projection"), inp("virtual_to_physical")
    # only the subaperture centroids of the LGS (the interaction itself is 5 GB at full
    # scale, read while the runner's model is also in memory)
    li = inp("layer_interaction", [f"wfs/{w}/centroids" for w in lgs])
    dms = [d.name for d in cfg.dms]
    meta = v2p.metadata.get("dms", {})
    if all(meta.get(d, {}).get("identity", False) for d in dms):
        pi = None
    else:
        pi = sla.block_diag(*[_array(v2p, "virtual_to_physical", f"{d}/Pi") for d in dms])
    cents = {w: _array(li, "layer_interaction", f"wfs/{w}/centroids") for w in lgs}
    tf = store.read(keys["temporal_filters"])
    filters = {}
    for loop in FILTER_LOOPS:
        if f"{loop}/num" not in tf.datasets:
            continue
        filters[loop] = Filter(
            num=_array(tf, "temporal_filters", f"{loop}/num"),
            den=_array(tf, "temporal_filters", f"{loop}/den"),
            gain_ramp=_array(tf, "temporal_filters", f"{loop}/gain_ramp"),
            rate_hz=float(_array(tf, "temporal_filters", f"{loop}/rate_hz")),
            delay_frames=float(_array(tf, "temporal_filters", f"{loop}/delay_frames")),
        )
    lo, tr = loop_products.lo, loop_products.truth
    return ProductSet(
        mc=loop_products.mc,
        h=loop_products.h,
        d_dm=loop_products.d_dm,
        r=_array(rec, "reconstructor", "R", stored_dtype=True),
        p=_array(proj, "projection", "P"),
        pi=pi,
        lgs_centroids=cents,
        m2c=dict(loop_products.m2c),
        filters=filters,
        lo_matrices=None if lo is None else dict(lo.matrices),
        lo_observed=None if lo is None else dict(lo.observed),
        lo_combiner=None if lo is None else dict(lo.combiner),
        ref_matrices=None if tr is None else dict(tr.matrices),
        ref_observed=None if tr is None else dict(tr.observed),
        ref_to_dm=None if tr is None else tr.to_dm,
        keys=keys,
    )


# --------------------------------------------------------------------------- shapes


def _expect(product: str, key: str | None, name: str, arr, shape: tuple) -> None:
    got = tuple(np.shape(arr))
    if got != tuple(shape):
        where = f" (key {key})" if key else ""
        raise ProductIntegrityError(
            f"product {product}{where}: dataset {name} has shape {got}, expected {tuple(shape)}"
        )
    if not np.all(np.isfinite(arr)):
        where = f" (key {key})" if key else ""
        raise ProductIntegrityError(f"product {product}{where}: dataset {name} is not finite")


def check_shapes(cfg: SystemConfig, pm: PhysicalModel, ps: ProductSet) -> None:
    """Every array's shape against the configuration and the runner's model; raises
    :class:`ProductIntegrityError` naming the product, its key and the dataset."""
    k = ps.keys.get
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    n_lgs = sum(pm.slope_slices[w].stop - pm.slope_slices[w].start for w in lgs)
    for d in pm.dms:
        m = ps.m2c.get(d.name)
        if m is None or m.ndim != 2 or m.shape[0] != d.n_actuators:
            raise ProductIntegrityError(
                f"product modal_basis (key {k('modal_basis')}): dataset {d.name}/m2c has shape "
                f"{None if m is None else m.shape}, expected ({d.n_actuators}, n_modes)"
            )
    n_modes = sum(m.shape[1] for m in ps.m2c.values())
    _expect("command_matrix", k("command_matrix"), "Mc", ps.mc, (n_modes, n_lgs))
    if ps.h is not None:
        _expect("polc", k("polc") or k("command_matrix"), "H", ps.h, (n_modes, n_modes))
    _expect("polc", k("polc"), "D_DM", ps.d_dm, (n_lgs, n_modes))
    n_layer = sum(layer.n_modes for layer in cfg.reconstruction)
    _expect("reconstructor", k("reconstructor"), "R", ps.r, (n_layer, n_lgs))
    _expect("projection", k("projection"), "P", ps.p, (n_modes, n_layer))
    if ps.pi is not None:
        _expect("virtual_to_physical", k("virtual_to_physical"), "Pi", ps.pi, (n_modes, n_modes))
    for w in lgs:
        n_sub = (pm.slope_slices[w].stop - pm.slope_slices[w].start) // 2
        _expect("layer_interaction", k("layer_interaction"), f"wfs/{w}/centroids",
                ps.lgs_centroids[w], (n_sub, 2))  # fmt: skip
    for loop, f in ps.filters.items():
        for name, arr in (("num", f.num), ("den", f.den), ("gain_ramp", f.gain_ramp)):
            if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ProductIntegrityError(
                    f"product temporal_filters (key {k('temporal_filters')}): dataset "
                    f"{loop}/{name} must be a non-empty finite 1-D array, got shape {arr.shape}"
                )
        if f.den[0] == 0:
            raise ProductIntegrityError(
                f"product temporal_filters (key {k('temporal_filters')}): {loop}/den[0] is 0"
            )
    for label, mats in (("lo", ps.lo_matrices), ("ref", ps.ref_matrices)):
        if mats is None:
            continue
        sensors = [w.name for w in cfg.wfs if w.kind == label]
        n_s = sum(pm.slope_slices[w].stop - pm.slope_slices[w].start for w in sensors)
        n_m = next(iter(mats.values())).shape[0]
        for pat, r in mats.items():
            _expect(f"multirate_lut/{label}", k(f"multirate_lut/{label}/{_label(pat)}"),
                    f"R ({_label(pat)})", r, (n_m, n_s))  # fmt: skip
    if ps.lo_combiner is not None and ps.lo_matrices is not None:  # together (__post_init__)
        n_lo = next(iter(ps.lo_matrices.values())).shape[0]
        for d in pm.dms:
            _expect("lo_reconstructor", k("lo_reconstructor"), f"combiner/{d.name}",
                    ps.lo_combiner[d.name], (d.n_actuators, n_lo))  # fmt: skip
    if ps.ref_to_dm is not None and ps.ref_matrices is not None:  # together (__post_init__)
        n_ref = next(iter(ps.ref_matrices.values())).shape[0]
        if ps.ref_to_dm.shape != (n_modes, n_ref):
            raise ProductIntegrityError(
                f"product ref_reconstructor (key {k('ref_reconstructor')}): its {n_ref} Ref "
                f"modes do not map onto the projection's layer modes "
                f"(Π P E has shape {ps.ref_to_dm.shape}, expected ({n_modes}, {n_ref}))"
            )


def _label(p) -> str:
    return "".join("1" if v else "0" for v in p)


# --------------------------------------------------------------------------- HO chain


def ttf_basis(centroids: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal orthonormal basis ``U`` (n_slopes, 3 n_wfs) of each LGS WFS's tip,
    tilt and focus slope signatures (x slopes then y slopes; tip: x = 1, tilt: y = 1,
    focus: the subaperture centroid ``(x_i, y_i)`` [m]), so that ``F_TTF = I − U Uᵀ``."""
    return TTFFilter.from_centres([np.asarray(c, dtype=float) for c in centroids]).basis()


def mc_factor_error(mc, r, p, pi, u) -> float:
    """``‖Mc − Π P R (I − U Uᵀ)‖_F / ‖Mc‖_F`` (``pi=None``: Π = I), by blocks of
    :data:`ROW_BLOCK` DM modes (no full-size temporary: 2 GB at full scale)."""
    pp = p if pi is None else pi @ p
    dt = r.dtype if r.dtype in (np.float32, np.float64) else np.float64
    u = u.astype(dt, copy=False)
    err2 = 0.0
    for a in range(0, mc.shape[0], ROW_BLOCK):
        pr = pp[a : a + ROW_BLOCK].astype(dt) @ r  # in R's own precision: no copy of R
        pr -= (pr @ u) @ u.T
        err2 += float(np.sum((mc[a : a + ROW_BLOCK] - pr) ** 2))
    scale = float(np.linalg.norm(mc))
    return math.sqrt(err2) / scale if scale > 0 and math.isfinite(scale) else math.inf


def polc_h_error(h, mc, d_dm) -> float:
    """``‖H − (I − Mc D_DM)‖_F / ‖Mc D_DM‖_F``."""
    md = mc @ d_dm
    return _rel(h, np.eye(md.shape[0]) - md, np.linalg.norm(md))


def _rel(a, b, scale) -> float:
    if not (scale > 0 and math.isfinite(scale)):
        return math.inf
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / scale)


def runner_ttf_signatures(pm: PhysicalModel, wfs: str) -> np.ndarray:
    """The runner's own (n_slopes, 3) slope signatures [rad per rad, rad per m⁻¹] of tip,
    tilt and focus (OPD ``x``, ``y``, ``(x² + y²)/2`` [m] on the WFS samples) at ``wfs``,
    placed in the full slope vector of the model."""
    s = pm.wfs_by_name(wfs)
    x, y = s.sampling.x, s.sampling.y
    out = np.zeros((pm.n_slopes, 3))
    sl = pm.slope_slices[wfs]
    for j, opd in enumerate((x, y, 0.5 * (x**2 + y**2))):
        out[sl, j] = s.sampling.gradient @ opd
    return out


def spectral_norm(m: np.ndarray) -> float:
    """``‖M‖₂``, from the largest eigenvalue of the smaller Gram matrix."""
    g = m @ m.T if m.shape[0] <= m.shape[1] else m.T @ m
    return float(np.sqrt(max(np.linalg.eigvalsh(g)[-1], 0.0)))


def ttf_leak(mc: np.ndarray, signatures: np.ndarray, norm: float | None = None) -> float:
    """Largest ``‖Mc a‖ / (‖Mc‖₂ ‖a‖)`` over the columns ``a`` of ``signatures``
    (``norm``: ``‖Mc‖₂`` when already known)."""
    n2 = spectral_norm(mc) if norm is None else float(norm)
    if not (n2 > 0 and math.isfinite(n2)):
        return math.inf
    return max(float(np.linalg.norm(mc @ a) / (n2 * np.linalg.norm(a))) for a in signatures.T)


def runner_dm_mode_response(cfg: SystemConfig, pm: PhysicalModel, m2c: dict) -> dict:
    """Per DM: the runner's LGS slopes [rad] per unit of each of the products' DM modes
    (their M2C), extrapolated to zero pixel size.

    The runner samples each subaperture on its pupil pixel ``h``; the slope of a smooth
    influence function then carries an error of first order in ``h`` (on mini, against
    the products: 0.068 / 0.034 / 0.017 of M4's response at oversampling 1 / 2 / 4). The
    response is measured on ``pm`` and on a calibration model of the same sensors and DMs
    at twice its oversampling (``RunnerOptions(atmosphere=False)``: no layers), and
    combined as ``2 T(h/2) − T(h)`` (Richardson): the first-order term cancels (mini,
    M4: 0.014 from oversampling 1 and 2, 0.0045 from 2 and 4). The finer model is built
    block by block — one WFS × DM at a time, never its dense interaction."""
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    rows = _rows(pm, lgs)
    fine = PhysicalModel(
        cfg,
        zenith_angle_deg=pm.zenith_angle_deg,
        options=replace(pm.options, oversampling=2 * pm.options.oversampling, atmosphere=False),
    )
    out = {}
    for dm in cfg.dms:
        m = m2c[dm.name]
        cols = pm.command_slices[dm.name]
        coarse = pm.dm_to_slopes[np.ix_(rows, np.arange(cols.start, cols.stop))] @ m
        finer = np.vstack([fine.dm_block(w, dm.name) @ m for w in lgs])
        out[dm.name] = 2.0 * finer - coarse
    return out


def dm_interaction_mismatch(
    cfg: SystemConfig,
    pm: PhysicalModel,
    m2c: dict,
    d_dm,
    *,
    per_mode: bool = False,
    response: dict | None = None,
) -> dict:
    """Per DM: ‖D_product − D_runner‖_F / ‖D_runner‖_F over the LGS slopes.

    ``D_runner`` is the runner's own linear, noise-free response of the products' DM modes
    (their M2C) on its independent DM and SH models, extrapolated to zero pixel size
    (:func:`runner_dm_mode_response`; ``response`` when already computed) — a
    calibration check: a product built for the wrong geometry (elevation node,
    mis-registration) disagrees with what the telescope-side model measures.
    ``per_mode``: the largest of the same ratio taken mode by mode (column by column),
    which a low-order error cannot hide in (the slopes of a unit-RMS tip are small
    beside a high-order mode's).
    """
    if response is None:
        response = runner_dm_mode_response(cfg, pm, m2c)
    out, col = {}, 0
    for dm in cfg.dms:
        m = m2c[dm.name]
        theirs = response[dm.name]
        ours = d_dm[:, col : col + m.shape[1]]
        col += m.shape[1]
        if per_mode:
            err = np.linalg.norm(ours - theirs, axis=0) / np.linalg.norm(theirs, axis=0)
            out[dm.name] = float(np.max(err))
        else:
            out[dm.name] = float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))
    return out


def _rows(pm: PhysicalModel, names: list[str]) -> np.ndarray:
    return np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in names]
    )


# --------------------------------------------------------------------------- filters


#: ``{loop: (config loop, controller)}`` of the ``temporal_filters`` loops.
config_loops = configured_loops


def controller_response(controller, z: np.ndarray) -> np.ndarray:
    """The configured controller's ``C(z)`` (``Integrator``: ``g/(1 − leak z⁻¹)``;
    ``IIRFilter``: ``g Π(z − zᵢ)/Π(z − pᵢ)``)."""
    if isinstance(controller, Integrator):
        return controller.gain / (1.0 - controller.leak / z)
    num = np.prod([z - zi for zi in controller.zeros], axis=0) if controller.zeros else 1.0
    den = np.prod([z - pi for pi in controller.poles], axis=0) if controller.poles else 1.0
    return controller.gain * num / den


def filter_response(num, den, z: np.ndarray) -> np.ndarray:
    """``Σ num_i z⁻ⁱ / Σ den_j z⁻ʲ``."""
    q = 1.0 / z
    return np.polyval(np.asarray(num)[::-1], q) / np.polyval(np.asarray(den)[::-1], q)


def response_error(f: Filter, controller, n: int = 64) -> float:
    """Largest ``|C_product − C_config| / |C_config|`` on ``n`` frequencies in (0, π]."""
    w = np.linspace(math.pi / n, math.pi, n)
    z = np.exp(1j * w)
    ref = controller_response(controller, z)
    return float(np.max(np.abs(filter_response(f.num, f.den, z) - ref) / np.abs(ref)))


def closed_loop_radius(num, den, delay_frames: float) -> float:
    """Spectral radius of the loop ``C = num/den`` (z⁻¹ coefficients) closed on the unit
    plant ``z^−d`` of the configuration's delay ``d``, fractional delays by the one rule
    :func:`~morfeo_calib.control.transfer.delay_taps` (``(1 − f) z^−n + f z^−(n+1)``, as
    the runner's delay line applies it): the largest |pole| of
    :func:`~morfeo_calib.control.analysis.closed_loop_radius`, the analysis' own — +∞ for
    an ill-posed (algebraic) loop."""
    return analysis_radius(TransferFunction(np.asarray(num, float), np.asarray(den, float)),
                           float(delay_frames))  # fmt: skip


def ramp_error(ramp: np.ndarray) -> float:
    """Largest deviation of a gain ramp from one that stays in [0, 1] and ends at 1."""
    r = np.asarray(ramp, float)
    return float(max(abs(r[-1] - 1.0), np.max(np.maximum(r - 1.0, 0.0)),
                     np.max(np.maximum(-r, 0.0))))  # fmt: skip


def filter_checks(
    cfg: SystemConfig, filters: dict, th: AlgebraicThresholds, key: str | None = None
) -> list[GateCheck]:
    """The ``temporal_filters_<loop>_*`` checks (module docstring); ``key``: the
    ``temporal_filters`` product's store key (each check's ``products``)."""
    out = []
    read = [key]
    for loop, (spec, controller) in config_loops(cfg).items():
        f = filters.get(loop)
        if f is None:
            continue
        name = f"temporal_filters_{loop}"
        rate = abs(f.rate_hz - spec.rate_hz) / spec.rate_hz
        delay = abs(f.delay_frames - spec.delay_frames) / max(spec.delay_frames, 1.0)
        out += [
            check(f"{name}_rate", rate, th.max_plant_claim_error, "<=", products=read),
            check(f"{name}_delay", delay, th.max_plant_claim_error, "<=", products=read),
            check(f"{name}_response", response_error(f, controller),
                  th.max_filter_response_error, "<=", products=read),
            check(f"{name}_ramp", ramp_error(f.gain_ramp), th.max_ramp_error, "<=",
                  products=read),
            check(f"{name}_stability", closed_loop_radius(f.num, f.den, spec.delay_frames),
                  th.max_closed_loop_radius, "<=", products=read),
            check(f"{name}_ramp_peak", ramp_peak_excess(cfg, loop, f, spec.delay_frames),
                  th.max_ramp_peak_excess, "<=", products=read),
        ]  # fmt: skip
    return out


def ramp_peak_excess(cfg: SystemConfig, loop: str, f, delay_frames: float) -> float:
    """How much the stored closure ramp raises the peak correction of a unit step
    disturbance present at closure over the abrupt closure's, relative — the loop closed
    as the runner closes it (the LO tip-tilt filter inside the complementary filter when
    the LO WFSs run at different rates) on the configured delay; ``inf`` if unstable."""
    tf = TransferFunction(np.asarray(f.num, float), np.asarray(f.den, float))
    if loop == "lo_tip_tilt":
        tf = lo_tip_tilt_transfer(tf, cfg.loops.lo.tracking_gain, lo_multirate(cfg))
    abrupt, ramped = step_peaks(tf, delay_frames, [np.ones(1), f.gain_ramp])
    if not (math.isfinite(abrupt) and math.isfinite(ramped)):
        return math.inf
    return float(ramped / abrupt - 1.0)


# --------------------------------------------------------------------------- NGS loops


def lo_closure_error(r_p: np.ndarray, d_p: np.ndarray, modes) -> float:
    """``G = R_p D_p``: the largest of ``|G_ii − 1|`` over ``modes`` (observed and
    controlled) and of the tip/tilt cross-talk ``|G_01|``, ``|G_10|`` (the LO modes have
    different units: only the diagonal and the tip/tilt block are unit-free)."""
    o = [int(i) for i in modes]
    if not o:
        return 0.0
    g = r_p @ d_p
    err = max(abs(g[i, i] - 1.0) for i in o)
    if 0 in o and 1 in o:
        err = max(err, abs(g[0, 1]), abs(g[1, 0]))
    return float(err)


def ref_gain_and_sign(r_p: np.ndarray, d_p: np.ndarray, modes) -> tuple[float, float]:
    """``G = (R_p D_p)[o, o]``: ``|mean diag G − 1|`` (the loop's gain) and the smallest
    real part of its eigenvalues (the loop's sign: an integrator ``x ← x − g G x``
    converges on every mode only if they are all > 0)."""
    o = np.asarray(sorted(int(i) for i in modes), dtype=int)
    if o.size == 0:
        return 0.0, 1.0
    g = (r_p @ d_p)[np.ix_(o, o)]
    return float(abs(np.mean(np.diag(g)) - 1.0)), float(np.min(np.linalg.eigvals(g).real))


def ngs_response(pm: PhysicalModel, sensors: list[str], commands: np.ndarray) -> np.ndarray:
    """The runner's noise-free slopes of ``sensors`` (stacked, config order) per column
    of ``commands`` (n_actuators_all, n)."""
    return pm.dm_to_slopes[_rows(pm, sensors)] @ commands


def pattern_mask(pm: PhysicalModel, sensors: list[str], pattern) -> np.ndarray:
    """Rows of the stacked ``sensors`` slopes that belong to the pattern's sensors."""
    return np.concatenate(
        [np.full(pm.slope_slices[n].stop - pm.slope_slices[n].start, bool(v))
         for n, v in zip(sensors, pattern, strict=True)]
    )  # fmt: skip


def _by_pattern(matrices: dict) -> list:
    return sorted(matrices, key=lambda p: _label(p)[::-1])


def lo_lut_checks(pm, sensors, matrices, observed, response, th, keys=None) -> list[GateCheck]:
    """``lo_lut_<pattern>``: :func:`lo_closure_error` of every pattern's matrix on the
    runner's own ``response`` (stacked LO slopes × LO modes), over the observed modes
    the combiner controls. ``keys``: the product set's keys (each check reads the
    pattern's ``multirate_lut`` entry and the ``lo_reconstructor``'s combiner)."""
    keys = keys or {}
    controlled = np.linalg.norm(response, axis=0) > 0
    out = []
    for pattern in _by_pattern(matrices):
        d_p = response * pattern_mask(pm, sensors, pattern)[:, None]
        modes = [i for i in observed[pattern] if controlled[int(i)]]
        err = lo_closure_error(matrices[pattern], d_p, modes)
        lab = _label(pattern)
        read = [keys.get(f"multirate_lut/lo/{lab}"), keys.get("lo_reconstructor")]
        out.append(check(f"lo_lut_{lab}", err, th.max_lo_closure_error, "<=", products=read))
    return out


def ref_lut_checks(pm, sensors, matrices, observed, response, th, keys=None) -> list[GateCheck]:
    """``ref_lut_<pattern>_gain`` / ``_sign`` (:func:`ref_gain_and_sign`) of every Ref
    pattern on the runner's own ``response`` (stacked Ref slopes × Ref modes). ``keys``:
    the product set's keys (each check reads the pattern's ``multirate_lut`` entry and
    the products of ``Π P E`` and M2C the response went through)."""
    keys = keys or {}
    through = [keys.get(n) for n in ("ref_reconstructor", "projection", "virtual_to_physical",
                                     "modal_basis")]  # fmt: skip
    out = []
    for pattern in _by_pattern(matrices):
        d_p = response * pattern_mask(pm, sensors, pattern)[:, None]
        gain, sign = ref_gain_and_sign(matrices[pattern], d_p, observed[pattern])
        lab = _label(pattern)
        read = [keys.get(f"multirate_lut/ref/{lab}"), *through]
        out += [check(f"ref_lut_{lab}_gain", gain, th.max_ref_gain_error, "<=", products=read),
                check(f"ref_lut_{lab}_sign", sign, th.min_ref_eigenvalue, ">=",
                      products=read)]  # fmt: skip
    return out


def lo_response(pm: PhysicalModel, sensors: list[str], combiner: dict) -> np.ndarray:
    """LO slopes (stacked ``sensors``) per LO mode of the products' ``combiner``."""
    n = next(iter(combiner.values())).shape[1]
    c = np.zeros((pm.n_commands, n))
    for dm, block in combiner.items():
        c[pm.command_slices[dm]] = block
    return ngs_response(pm, sensors, c)


def ref_response(pm: PhysicalModel, sensors: list[str], m2c: dict, to_dm: np.ndarray):
    """Ref slopes (stacked ``sensors``) per Ref mode: the DM modes ``to_dm`` (Π P E) of
    one unit of each Ref mode, through the products' M2C."""
    b = np.zeros((pm.n_commands, to_dm.shape[0]))
    col = 0
    for d in pm.dms:
        m = m2c[d.name]
        b[pm.command_slices[d.name], col : col + m.shape[1]] = m
        col += m.shape[1]
    return ngs_response(pm, sensors, b @ to_dm)


# --------------------------------------------------------------------------- runner


def factor_checks(cfg: SystemConfig, ps: ProductSet, th: AlgebraicThresholds | None = None):
    """``mc_factors`` and ``polc_h_consistent``: ``Mc`` and ``H`` recomputed from their
    stored factors. Needs no runner model, so the gate makes them first and drops ``R``
    and ``P`` (7 GB at full scale) before building it. ``None`` when the factors' shapes do
    not chain (:func:`check_shapes` then names the product)."""
    th = th or AlgebraicThresholds()
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    n_modes, n_slopes = ps.mc.shape
    if ps.r.shape[1:] != (n_slopes,) or ps.p.shape != (n_modes, ps.r.shape[0]):
        return None
    if any(w not in ps.lgs_centroids for w in lgs):
        return None
    u = ttf_basis([ps.lgs_centroids[w] for w in lgs])
    if u.shape[0] != n_slopes:
        return None
    tol = th.max_mc_factor_error
    if ps.r.dtype == np.float32:  # products computed in float32 (compute.dtype)
        tol = max(tol, th.max_mc_factor_error_float32)
    k = ps.keys.get
    read = [k(n) for n in ("command_matrix", "reconstructor", "projection",
                           "virtual_to_physical", "layer_interaction")]  # fmt: skip
    out = [check("mc_factors", mc_factor_error(ps.mc, ps.r, ps.p, ps.pi, u), tol, "<=",
                 products=read)]  # fmt: skip
    if ps.h is not None and ps.h.shape == (n_modes, n_modes) and ps.d_dm is not None:
        out.append(check("polc_h_consistent", polc_h_error(ps.h, ps.mc, ps.d_dm),
                         th.max_h_error, "<=",
                         products=[k("command_matrix"), k("polc")]))  # fmt: skip
    return tuple(out)


def without_factors(ps: ProductSet) -> ProductSet:
    """``ps`` with ``R`` and ``P`` replaced by zero-stride stand-ins of their shape and
    dtype (for :func:`check_shapes`), their memory released."""
    return replace(
        ps,
        r=np.broadcast_to(np.zeros((), ps.r.dtype), ps.r.shape),
        p=np.broadcast_to(np.zeros((), ps.p.dtype), ps.p.shape),
    )


def algebraic_checks(
    cfg: SystemConfig,
    pm: PhysicalModel,
    ps: ProductSet,
    th: AlgebraicThresholds | None = None,
    factors: tuple[GateCheck, ...] | None = None,
) -> tuple[GateCheck, ...]:
    """Every algebraic check of ``ps`` on the runner ``pm`` (module docstring), in a fixed
    order; :func:`check_shapes` first (raises on a malformed set). ``factors``: the
    :func:`factor_checks` already made (before the runner's model was built)."""
    th = th or AlgebraicThresholds()
    check_shapes(cfg, pm, ps)
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    out = list(factors if factors is not None else factor_checks(cfg, ps, th) or ())
    response = runner_dm_mode_response(cfg, pm, ps.m2c)
    mis = dm_interaction_mismatch(cfg, pm, ps.m2c, ps.d_dm, response=response)
    dm_read = [ps.keys.get("polc"), ps.keys.get("modal_basis")]  # D_DM, M2C
    out += [check(f"dm_interaction_{d}", v, th.max_dm_interaction_mismatch, "<=",
                  products=dm_read) for d, v in mis.items()]  # fmt: skip
    mis = dm_interaction_mismatch(cfg, pm, ps.m2c, ps.d_dm, per_mode=True, response=response)
    del response
    out += [check(f"dm_interaction_modes_{d}", v, th.max_dm_mode_mismatch, "<=",
                  products=dm_read) for d, v in mis.items()]  # fmt: skip
    rows = _rows(pm, lgs)
    n2 = spectral_norm(ps.mc)
    for w in lgs:
        sig = runner_ttf_signatures(pm, w)[rows]
        leak = ttf_leak(ps.mc, sig, n2)
        out.append(check(f"mc_ttf_blind_{w}", leak, th.max_ttf_leak, "<=",
                         products=[ps.keys.get("command_matrix")]))  # fmt: skip
    out += filter_checks(cfg, ps.filters, th, key=ps.keys.get("temporal_filters"))
    if ps.lo_matrices is not None and ps.lo_combiner is not None:
        sensors = [w.name for w in cfg.wfs if w.kind == "lo"]
        resp = lo_response(pm, sensors, ps.lo_combiner)
        out += lo_lut_checks(pm, sensors, ps.lo_matrices, ps.lo_observed, resp, th, ps.keys)
    if ps.ref_matrices is not None and ps.ref_to_dm is not None:
        sensors = [w.name for w in cfg.wfs if w.kind == "ref"]
        resp = ref_response(pm, sensors, ps.m2c, ps.ref_to_dm)
        out += ref_lut_checks(pm, sensors, ps.ref_matrices, ps.ref_observed, resp, th, ps.keys)
    return tuple(out)
