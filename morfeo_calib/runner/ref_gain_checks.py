"""The gate's checks of the Ref gain table, ``ref_gain_lut_*`` (issue 29).

The ``ref_gain_lut`` product holds the Ref integrator gain per (NGS R magnitude, Ref
frame rate); the RTC reads it through :func:`~morfeo_calib.ncpa.gain.lookup_gain` (``ncpa
ref-gain``). The gate compares it with **the runner's own optimum of its Ref loop**,
computed here from the runner's models only:

* **Loop** (per Ref frame): the configured controller ``C`` (``Integrator``
  ``g/(1 − leak q)``, ``IIRFilter`` ``g Π(z − zᵢ)/Π(z − pᵢ)``, written here as
  polynomials in ``q = z⁻¹``), the plant ``q^D`` with ``D`` the configured Ref delay
  rounded to whole frames (≥ 1, as the runner applies it); a measurement input ``u``
  reaches the offset through ``T = C q^D/(1 + C q^D)``.
* **Noise**: the runner's own Shack-Hartmann noise model
  (:func:`~morfeo_calib.runner.sh_noise.wfs_noise_model`: photon + read noise of its
  sampling, the star at magnitude ``m`` in the WFS band, integration ``1/f``) through the
  Ref reconstructor the runner's Ref loop applies (the all-valid pattern's matrix): per
  frame ``σ_n² = mean_o Σ_j R_oj² σ_j²`` over the observed modes ``o``; the offset's
  variance ``σ_n² ‖T‖₂²``, the H2 norm solved exactly (discrete Lyapunov equation of a
  state-space realisation; ``g/(2 − g)`` for an integrator with one frame of delay).
* **TIQSA turbulence** (``ncpa.ref_gain.tiqsa_rms_nm``, ``tiqsa_corner_hz``): a
  first-order Gauss-Markov process, the AR(1) ``a = exp(−2π f_c/f)`` of variance
  ``σ_t²``, through ``T``: ``σ_t² (1 − a²) ‖T/(1 − a q)‖₂²`` (its leak into the offsets).
* **Drift** (``ncpa_drift_nm_per_s``): a ramp of ``v = drift/f`` per frame leaves the
  steady error ``v ε``, ``ε = lim_{q→1} S/(1 − q)`` (``1/g`` for an integrator; infinite
  without a pole at ``z = 1``).

The optimum minimises ``noise² + leak² + tracking²`` over the gains that keep the loop
stable with ``‖S‖∞ < 2`` and the leak ≤ ``max_tiqsa_leak_nm`` — a log grid, then a
bounded scalar minimisation. Checks:

* ``ref_gain_lut_axes``: the table's nodes against ``ncpa.ref_gain`` and the gain's shape
  (n_mag, n_rate) — largest relative node difference, ``inf`` when a count or the shape
  differs (a transposed table) — ≤ 1e-9;
* ``ref_gain_lut_sign``: the number of gains that are not finite and > 0 — ≤ 0;
* ``ref_gain_lut_order``: fainter → lower gain: the largest ``ln(g(m_{i+1})/g(m_i))``
  over adjacent magnitude nodes at every rate — ≤ 0 (steps below 1e-9 count as equal: a
  plateau where the leak limit binds is allowed); correct mini −0.055;
* ``ref_gain_lut_optimum_<rate>hz``: at every magnitude node and half-way between nodes,
  the looked-up gain (:func:`~morfeo_calib.ncpa.gain.lookup_gain`, what ``ncpa
  ref-gain`` returns) against the runner's optimum: the largest ``|log₂(g/g_opt)|`` —
  ≤ :data:`MAX_LOG2_GAIN_ERROR` = 0.5 (a factor √2).

Correct mini table: ``|log₂|`` 0.110 – 0.150 over the five rates (the runner's R-band
photometry gives 10 % fewer photons than the pipeline's, so a read-noise-limited star
has 10 % more noise and a 7 % lower optimum gain: the faint half of the table sits
6 – 10 % above the runner's optimum; the bright end, where the TIQSA leak limit binds,
agrees to 1 %). Mutations written into the store (tests/integration/
test_gate_ncpa_mutations.py): ×3 1.69 at every rate; reversed in magnitude: order 0.99,
optimum 5.9 – 6.3; the rate columns rolled 0.76 – 3.9; transposed: axes ``inf``; one
node's sign: ``ref_gain_lut_sign`` 1. Cost on mini: 0.7 s (15 points × 5 rates).

The runner's noise model is evaluated for the centroid the slope computer runs: its
window as the configuration defines it (``ngs_centroiding.window_pixels``, else about two
spot FWHM: :func:`~morfeo_calib.sensors.noise.ngs_window_pixels` — a fact of the RTC's
configuration, not of the table under test), the window the table's noise model
(``sensors/windowed_cog.py``) assumes since issue 31; an untruncated
centroid over the whole 28 × 28-pixel subaperture (the table's model before) would charge
the read noise of every pixel and put its optimum 1 – 32 × lower.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config.models import Integrator
from morfeo_calib.runner.checks import check as _check

#: Largest |log₂| of the table's gain over the runner's optimum (module docstring).
MAX_LOG2_GAIN_ERROR = 0.5
MAX_AXIS_ERROR = 1e-9
#: Largest log increase of the gain towards a fainter star; steps below the tolerance
#: [ln] count as equal gains.
MAX_ORDER_ERROR = 0.0
ORDER_TOLERANCE = 1e-9
_NM = 1e-9


def controller_polynomials(controller, gain: float) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of the configured controller at ``gain`` as polynomials in ``q = z⁻¹``
    (ascending powers)."""
    if isinstance(controller, Integrator):
        return np.array([float(gain)]), np.array([1.0, -float(controller.leak)])
    nz, npole = len(controller.zeros), len(controller.poles)
    if nz > npole:
        raise ValueError("an improper Ref controller (more zeros than poles)")
    # ×z^−npole: Π(1 − zᵢ q) q^(npole − nz) / Π(1 − pᵢ q); the ascending coefficients of
    # Π(1 − rᵢ q) are the descending ones of Π(x − rᵢ), np.poly's
    num = float(gain) * np.concatenate(
        [np.zeros(npole - nz), np.atleast_1d(np.poly(np.asarray(controller.zeros, float)))]
    )
    den = np.atleast_1d(np.poly(np.asarray(controller.poles, float)))
    return num, den


def _poly_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.convolve(a, b)


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, np.zeros(n - a.size)])


def h2_squared(b: np.ndarray, a: np.ndarray) -> float:
    """``‖b/a‖₂²`` of a **stable** discrete transfer function (:func:`stable_and_robust`
    first), ``b``, ``a`` polynomials in ``q`` (ascending, ``a[0] ≠ 0``): the output
    variance for unit white input, from the discrete Lyapunov equation of its
    controllable canonical form."""
    n = max(a.size, b.size)
    a, b = _pad(np.asarray(a, float), n) / a[0], _pad(np.asarray(b, float), n) / a[0]
    if n == 1:
        return float(b[0] ** 2)
    k = n - 1
    big_a = np.zeros((k, k))
    big_a[0, :] = -a[1:]
    big_a[1:, :-1] = np.eye(k - 1)
    big_b = np.zeros((k, 1))
    big_b[0, 0] = 1.0
    c = (b[1:] - b[0] * a[1:]).reshape(1, k)
    # P = A P Aᵀ + B Bᵀ, vectorised (k ≤ a few): (I − A⊗A) vec P = vec(B Bᵀ)
    q = (big_b @ big_b.T).ravel()
    p = np.linalg.solve(np.eye(k * k) - np.kron(big_a, big_a), q).reshape(k, k)
    return float(b[0] ** 2 + (c @ p @ c.T)[0, 0])


def loop_polynomials(controller, gain: float, delay: int):
    """(num·q^D, den + num·q^D, den): ``T``'s numerator and the closed loop's
    characteristic polynomial, and the controller's denominator (all in ``q``)."""
    num, den = controller_polynomials(controller, gain)
    nq = np.concatenate([np.zeros(delay), num])
    n = max(nq.size, den.size)
    return _pad(nq, n), _pad(den, n) + _pad(nq, n), den


def stable_and_robust(controller, gain: float, delay: int) -> bool:
    """Closed loop stable on the plant ``q^D`` and ``‖S‖∞ < 2`` (on 4096 frequencies)."""
    _, char, den = loop_polynomials(controller, gain, delay)
    r = np.roots(char[::-1])
    if r.size and np.min(np.abs(r)) <= 1.0:  # roots in q inside the unit disc: z poles out
        return False
    w = np.linspace(0.0, math.pi, 4096)
    q = np.exp(-1j * w)
    s = np.polyval(_pad(den, char.size)[::-1], q) / np.polyval(char[::-1], q)
    return bool(np.max(np.abs(s)) < 2.0)


def ramp_error(controller, gain: float, delay: int) -> float:
    """``ε = lim_{q→1} S/(1 − q)`` [frames] (module docstring)."""
    num, den = controller_polynomials(controller, gain)
    if abs(np.sum(den)) > 1e-12 * np.sum(np.abs(den)):
        return math.inf
    quotient, _ = np.polynomial.polynomial.polydiv(den, np.array([1.0, -1.0]))
    return float(np.sum(quotient) / np.sum(num))


def cost_terms(controller, gain, delay, noise_var, tiqsa_var, a_tiqsa, drift):
    """(noise, TIQSA leak, tracking) RMS [m] of the Ref offsets at ``gain``."""
    nq, char, _ = loop_polynomials(controller, gain, delay)
    noise = math.sqrt(noise_var * h2_squared(nq, char))
    leak = 0.0
    if tiqsa_var > 0:
        ar = np.array([1.0, -a_tiqsa])
        leak = math.sqrt(tiqsa_var * (1 - a_tiqsa**2) * h2_squared(nq, _poly_mul(char, ar)))
    track = drift * ramp_error(controller, gain, delay) if drift > 0 else 0.0
    return noise, leak, track


@dataclass(frozen=True)
class RefLoopModel:
    """The runner's Ref loop at one frame rate (module docstring), tabulated on
    :data:`N_GRID` gains log-spaced over those that keep the loop stable and robust with
    the TIQSA leak within its limit: ``ln_gain``, the white-noise gain ``‖T‖₂²``, the
    leak variance [m²] and the tracking error [m] (each independent of the noise)."""

    ln_gain: np.ndarray
    noise_gain: np.ndarray
    leak_var: np.ndarray
    tracking: np.ndarray


#: Gains tabulated per rate (a parabola through the best three refines the minimum).
N_GRID = 160


@functools.lru_cache(maxsize=8)
def robust_ln_gains(controller, delay: int) -> tuple[float, float] | None:
    """(ln g) span of the gains on a log grid 1e-9 … 2 (120 points) that keep the loop
    stable and robust (:func:`stable_and_robust`); ``None`` when none does."""
    coarse = np.linspace(math.log(1e-9), math.log(2.0), 120)
    ok = [i for i, x in enumerate(coarse) if stable_and_robust(controller, math.exp(x), delay)]
    return (float(coarse[ok[0]]), float(coarse[ok[-1]])) if ok else None


def ref_loop_model(cfg, rate_hz: float) -> RefLoopModel:
    """:class:`RefLoopModel` of ``cfg``'s Ref loop at ``rate_hz``: the robust gains on a
    log grid 1e-9 … 2, their upper end lowered (bisection) to the leak limit."""
    t = cfg.ncpa.ref_gain
    ctrl = cfg.loops.ref.controller
    delay = max(int(round(cfg.loops.ref.delay_frames)), 1)
    tiqsa = (t.tiqsa_rms_nm * _NM) ** 2
    a = math.exp(-2.0 * math.pi * t.tiqsa_corner_hz / rate_hz)
    drift = t.ncpa_drift_nm_per_s * _NM / rate_hz
    max_leak = t.max_tiqsa_leak_nm * _NM

    def terms(lg: float) -> tuple[float, float, float]:
        return cost_terms(ctrl, math.exp(lg), delay, 1.0, tiqsa, a, drift)

    robust = robust_ln_gains(ctrl, delay)
    if robust is None:
        empty = np.zeros(0)
        return RefLoopModel(empty, empty, empty, empty)
    lo, hi = robust
    if terms(lo)[1] > max_leak:
        hi = lo
    elif terms(hi)[1] > max_leak:  # the leak grows with the gain
        x0, x1 = lo, hi
        for _ in range(60):
            mid = 0.5 * (x0 + x1)
            x0, x1 = (mid, x1) if terms(mid)[1] <= max_leak else (x0, mid)
        hi = x0
    grid = np.linspace(lo, hi, N_GRID) if hi > lo else np.array([lo])
    rows = np.array([terms(x) for x in grid])
    return RefLoopModel(grid, rows[:, 0] ** 2, rows[:, 1] ** 2, rows[:, 2])


def runner_optimal_gain(model: RefLoopModel, noise_var_m2: float) -> float:
    """The gain minimising ``noise² + leak² + tracking²`` [m²] of ``model`` for a modal
    noise ``noise_var_m2`` [m² per frame] (module docstring): the tabulated minimum,
    refined by the parabola through it and its neighbours (in ``ln g``); NaN when no gain
    is robust."""
    x = model.ln_gain
    if x.size == 0:
        return math.nan
    j = noise_var_m2 * model.noise_gain + model.leak_var + model.tracking**2
    i = int(np.argmin(j))
    if 0 < i < x.size - 1:
        y0, y1, y2 = j[i - 1], j[i], j[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den > 0:
            h = x[i + 1] - x[i]
            return math.exp(float(x[i] + 0.5 * h * (y0 - y2) / den))
    return math.exp(float(x[i]))


def ref_samplings(cfg) -> dict:
    """The runner's sampling of every Ref WFS (``validation.oversampling``, lenslet axes)."""
    from morfeo_calib.runner.phase_screens import screen_pixel_m
    from morfeo_calib.runner.sh_model import subaperture_sampling

    px = screen_pixel_m(cfg, int(cfg.validation.oversampling))
    return {w.name: subaperture_sampling(cfg, w, px, "lenslet") for w in cfg.wfs
            if w.kind == "ref"}  # fmt: skip


def runner_modal_noise(
    cfg,
    r_matrix,
    observed,
    magnitude: float,
    rate_hz: float,
    zenith_angle_deg: float,
    samplings: dict | None = None,
) -> float:
    """``σ_n²`` [m² per frame] of the Ref modes with every Ref star at ``magnitude`` (its
    WFS band) and integration ``1/rate_hz``: the runner's noise model
    (:func:`~morfeo_calib.runner.sh_noise.wfs_noise_model`, the CoG over the configured
    window) through the Ref matrix ``r_matrix`` (Ref modes × Ref slopes, config order),
    mean over ``observed``; ``samplings``: :func:`ref_samplings` (made when not given)."""
    from morfeo_calib.runner.sh_noise import wfs_noise_model
    from morfeo_calib.sensors.noise import ngs_window_pixels

    samplings = samplings or ref_samplings(cfg)
    var = []
    for w in cfg.wfs:
        if w.kind != "ref":
            continue
        stars = tuple(
            s.model_copy(update={"magnitudes": {**s.magnitudes, w.band: float(magnitude)}})
            if s.name == w.source
            else s
            for s in cfg.ngs
        )
        c2 = cfg.model_copy(update={"ngs": stars})
        nm = wfs_noise_model(c2, w, samplings[w.name], zenith_angle_deg=zenith_angle_deg,
                             integration_time_s=1.0 / rate_hz,
                             window_pixels=ngs_window_pixels(c2, w))  # fmt: skip
        var.append(nm.variance())
    v = np.concatenate(var)
    r = np.asarray(r_matrix, dtype=float)
    if r.shape[1] != v.size:
        raise ValueError(f"Ref matrix of {r.shape[1]} slopes, the runner's Ref WFS {v.size}")
    o = np.asarray(sorted(observed), dtype=int)
    return float(np.mean((r[o] ** 2) @ v))


def _rate_label(rate: float) -> str:
    return f"{rate:.3g}".replace(".", "_")


def ref_gain_checks(cfg, store, truth, zenith_angle_deg: float):
    """The ``ref_gain_lut_*`` checks (module docstring) of the store's ``ref_gain_lut`` of
    ``cfg`` with the runner's Ref loop ``truth`` (:class:`~morfeo_calib.runner.truth_loop.
    TruthProducts`) and their figures; none without a table in the store or a Ref loop."""
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.ncpa.gain import lookup_gain
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph

    items = plan(cfg, default_graph(), store, ["ref_gain_lut"], [{}])
    key = next(it.key for it in items if it.stage.name == "ref_gain_lut")
    if truth is None or not store.has(key):
        return (), {}
    p = store.read(key)
    cfg_t = cfg.ncpa.ref_gain
    mags_c = np.asarray(cfg_t.r_magnitudes, dtype=float)
    rates_c = np.asarray(cfg_t.frame_rates_hz, dtype=float)
    try:
        mags = np.asarray(p.datasets["r_magnitude"].data, dtype=float)
        rates = np.asarray(p.datasets["frame_rate_hz"].data, dtype=float)
        gain = np.asarray(p.datasets["gain"].data, dtype=float)
        axis_err = 0.0
        if mags.shape != mags_c.shape or rates.shape != rates_c.shape:
            axis_err = math.inf
        elif gain.shape != (mags.size, rates.size):
            axis_err = math.inf
        else:
            axis_err = max(float(np.max(np.abs(mags - mags_c) / np.maximum(abs(mags_c), 1))),
                           float(np.max(np.abs(rates - rates_c) / rates_c)))  # fmt: skip
    except KeyError as exc:
        return (_check("ref_gain_lut_axes", math.inf, MAX_AXIS_ERROR, "<=", products=(key,)),), {
            "key": key, "error": f"missing dataset {exc}"}  # fmt: skip
    checks = [_check("ref_gain_lut_axes", axis_err, MAX_AXIS_ERROR, "<=", products=(key,))]
    if not math.isfinite(axis_err):
        return tuple(checks), {"key": key, "error": "axes or gain shape differ from the nodes"}
    bad = int(np.sum(~(np.isfinite(gain) & (gain > 0))))
    checks.append(_check("ref_gain_lut_sign", bad, 0, "<=", products=(key,)))
    if bad:
        order = math.inf
    else:
        step = np.diff(np.log(gain), axis=0)
        step[np.abs(step) < ORDER_TOLERANCE] = 0.0  # equal: a plateau at the leak limit
        order = float(np.max(step)) if mags.size > 1 else 0.0
    checks.append(_check("ref_gain_lut_order", order, MAX_ORDER_ERROR, "<=", products=(key,)))
    pattern = max(truth.matrices, key=lambda pt: (sum(pt), pt))  # the all-valid pattern
    r, observed = truth.matrices[pattern], truth.observed[pattern]
    r_key = truth.keys.get("multirate_lut") or truth.keys.get("ref_reconstructor")
    points = np.sort(np.concatenate([mags, 0.5 * (mags[1:] + mags[:-1])]))
    figures: dict = {"key": key, "points": {}}
    smp = ref_samplings(cfg)
    for rate in rates:
        worst, rows = 0.0, []
        model = ref_loop_model(cfg, float(rate))
        for m in points:
            var = runner_modal_noise(cfg, r, observed, m, rate, zenith_angle_deg, smp)
            g_opt = runner_optimal_gain(model, var)
            try:
                with np.errstate(invalid="ignore"):  # a gain ≤ 0 (ref_gain_lut_sign) → NaN
                    g = lookup_gain(p, m, rate)
            except (MorfeoError, ValueError):
                g = math.nan
            err = abs(math.log2(g / g_opt)) if g > 0 and g_opt > 0 else math.inf
            worst = max(worst, err) if math.isfinite(err) else math.inf
            rows.append({"r_magnitude": float(m), "gain": g, "runner_optimum": g_opt,
                         "modal_noise_nm": math.sqrt(var) / _NM})  # fmt: skip
        figures["points"][f"{rate:g}"] = rows
        checks.append(_check(f"ref_gain_lut_optimum_{_rate_label(rate)}hz", worst,
                             MAX_LOG2_GAIN_ERROR, "<=", products=(key, r_key)))  # fmt: skip
    return tuple(checks), figures
