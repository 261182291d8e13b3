"""The Ref (truth-sensing) integrator gain look-up table (seed Sec. "Gain Scheduling": Ref
gains "selected from a LUT based on the NGS R-band magnitude and the selected framerate").

For one node — every Ref NGS of R magnitude ``m``, the Ref loop at frame rate ``f_s``
with the configured controller shape and delay (:mod:`morfeo_calib.control.analysis`
conventions: C(z) the controller, plant z⁻ᵈ, ``S`` rejection, ``N`` noise transfer) —
the cost per Ref mode [m²] is

    J(g) = σ_n²·n(g) + ∫₀^{f_s/2} Φ_t(f)·|N(f)|² df + (v·ε(g))²

* noise: ``σ_n²`` [m² per frame] the modal noise variance, ``Σ_j R_mj² σ_j²`` averaged
  over the observed modes of the ``ref_reconstructor`` ``R``, with the Ref slope
  variances ``σ_j²`` of :func:`morfeo_calib.sensors.noise.wfs_slope_noise` at magnitude
  ``m`` and integration ``1/f_s``; ``n(g) = (2/f_s)∫|N|² df`` the white-noise gain
  (``g/(2 − g)`` for an integrator with a one-frame delay);
* TIQSA leakage: the turbulence residual the Ref WFS see at low frequency, a first-order
  low-pass PSD ``Φ_t(f) = σ_t²·(2/(π f_c))/(1 + (f/f_c)²)`` (``tiqsa_rms_nm``,
  ``tiqsa_corner_hz``), printed into the offsets through ``N``;
* NCPA tracking: a drift of ``v`` [m per frame] (``ncpa_drift_nm_per_s / f_s``) leaves the
  steady-state error ``v·ε(g)``, ``ε = lim_{z→1} S(z)/(1 − z⁻¹)`` (``1/g`` for an
  integrator; infinite without one).

The gain minimises ``J`` over the robust gains (‖S‖∞ < 2) subject to the TIQSA leak
staying below ``max_tiqsa_leak_nm`` (the leak grows with the gain): a log grid, then a
bounded scalar minimisation in ``log g``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from morfeo_calib.control.adapters import from_controller
from morfeo_calib.control.analysis import noise_transfer, rejection_transfer, robust_gain_intervals
from morfeo_calib.ncpa.axes import AxisOutOfRange
from morfeo_calib.units import NM

_N_FREQ = 3000


@dataclass(frozen=True)
class GainModel:
    """The disturbances of one node (module docstring), SI units, per Ref mode."""

    noise_var_m2: float  # σ_n² per frame
    tiqsa_rms_m: float
    tiqsa_corner_hz: float
    drift_m_per_frame: float
    rate_hz: float


def _freqs(rate_hz: float) -> np.ndarray:
    return np.concatenate(
        [[0.0], np.logspace(math.log10(rate_hz * 1e-8), math.log10(rate_hz / 2), _N_FREQ)]
    )


def _controller(controller, gain: float):
    return from_controller(controller.model_copy(update={"gain": float(gain)}))


def noise_gain(controller, delay_frames: float, gain: float, rate_hz: float = 1.0) -> float:
    """``(2/f_s)∫₀^{f_s/2}|N|² df``: the output variance for unit white noise per frame."""
    f = _freqs(rate_hz)
    n = noise_transfer(_controller(controller, gain), delay_frames).frequency_response(f, rate_hz)
    return float(np.trapezoid(np.abs(n) ** 2, f) * 2.0 / rate_hz)


def tiqsa_leak_var(controller, delay_frames: float, gain: float, m: GainModel) -> float:
    """``∫Φ_t|N|² df`` [m²] (module docstring)."""
    if m.tiqsa_rms_m == 0.0:
        return 0.0
    f = _freqs(m.rate_hz)
    n = noise_transfer(_controller(controller, gain), delay_frames).frequency_response(f, m.rate_hz)
    fc = m.tiqsa_corner_hz
    psd = m.tiqsa_rms_m**2 * (2.0 / (math.pi * fc)) / (1.0 + (f / fc) ** 2)
    return float(np.trapezoid(psd * np.abs(n) ** 2, f))


def ramp_error(controller, delay_frames: float, gain: float) -> float:
    """``ε = lim_{z→1} S(z)/(1 − z⁻¹)`` [frames]: steady error per unit drift per frame."""
    s = rejection_transfer(_controller(controller, gain), delay_frames)
    q, r = np.polynomial.polynomial.polydiv(np.asarray(s.num, float), np.array([1.0, -1.0]))
    if np.max(np.abs(r)) > 1e-12 * max(1.0, float(np.max(np.abs(s.num)))):
        return math.inf
    return float(np.sum(q) / np.sum(s.den))


def cost_terms(controller, delay_frames: float, gain: float, m: GainModel) -> tuple[float, ...]:
    """(noise, TIQSA leak, tracking) RMS [m] per Ref mode at ``gain``."""
    f = _freqs(m.rate_hz)
    tf = noise_transfer(_controller(controller, gain), delay_frames)
    n2 = np.abs(tf.frequency_response(f, m.rate_hz)) ** 2
    noise = math.sqrt(m.noise_var_m2 * float(np.trapezoid(n2, f)) * 2.0 / m.rate_hz)
    fc = m.tiqsa_corner_hz
    psd = m.tiqsa_rms_m**2 * (2.0 / (math.pi * fc)) / (1.0 + (f / fc) ** 2)
    tiqsa = math.sqrt(float(np.trapezoid(psd * n2, f)))
    track = m.drift_m_per_frame * ramp_error(controller, delay_frames, gain)
    return noise, tiqsa, track


def optimal_gain(controller, delay_frames: float, m: GainModel, max_leak_m: float = math.inf):
    """The gain minimising the cost (module docstring) and its (noise, leak, tracking)."""
    ivs = robust_gain_intervals(_controller(controller, 1.0), delay_frames)
    if not ivs:
        raise ValueError("no robust gain for the Ref controller")
    lo, hi = max(ivs[0][0], 1e-9), min(ivs[0][1], 2.0) * (1 - 1e-6)
    if max_leak_m < math.inf and m.tiqsa_rms_m > 0:
        leak = lambda lg: math.sqrt(tiqsa_leak_var(controller, delay_frames, math.exp(lg), m))  # noqa: E731
        if leak(math.log(lo)) >= max_leak_m:
            hi = lo
        elif leak(math.log(hi)) > max_leak_m:
            hi = math.exp(
                brentq(lambda lg: leak(lg) - max_leak_m, math.log(lo), math.log(hi), xtol=1e-10)
            )

    def j(lg: float) -> float:
        n, t, r = cost_terms(controller, delay_frames, math.exp(lg), m)
        return n * n + t * t + r * r

    if hi <= lo:
        g = lo
    else:
        grid = np.linspace(math.log(lo), math.log(hi), 33)
        vals = [j(x) for x in grid]
        i = int(np.argmin(vals))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = minimize_scalar(j, bounds=(a, b), method="bounded", options={"xatol": 1e-7})
        g = math.exp(res.x) if res.fun <= vals[i] else math.exp(grid[i])
    return g, cost_terms(controller, delay_frames, g, m)


def reconstructor_noise_gain(r: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """``R_mj²`` of the observed modes (n_observed, n_slopes): the modal noise variance of
    mode ``m`` is this row times the slope variances."""
    return np.asarray(r, dtype=float)[np.asarray(observed, dtype=int)] ** 2


def ref_slope_variances(cfg, r_magnitude: float, rate_hz: float) -> np.ndarray:
    """Slope noise variances [rad²] of the Ref WFS (config order, x then y slopes) with every
    Ref NGS at R magnitude ``r_magnitude`` (in its WFS band; colour 0 when the band is not R)
    and integration ``1/rate_hz``."""
    from morfeo_calib.sensors.noise import wfs_slope_noise

    out = []
    for w in cfg.wfs:
        if w.kind != "ref":
            continue
        stars = tuple(
            s.model_copy(update={"magnitudes": {**s.magnitudes, w.band: float(r_magnitude)}})
            if s.name == w.source
            else s
            for s in cfg.ngs
        )
        c2 = cfg.model_copy(update={"ngs": stars})
        sn = wfs_slope_noise(c2, w.model_copy(update={"frame_rate_hz": float(rate_hz)}))
        out += [sn.xx, sn.yy]
    return np.concatenate(out)


@dataclass(frozen=True)
class GainTable:
    r_magnitudes: np.ndarray
    frame_rates_hz: np.ndarray
    gain: np.ndarray  # (n_mag, n_rate)
    noise_m: np.ndarray
    tiqsa_m: np.ndarray
    tracking_m: np.ndarray
    modal_noise_m: np.ndarray  # σ_n per frame


def gain_table(cfg, r2: np.ndarray) -> GainTable:
    """The LUT on ``cfg.ncpa.ref_gain``'s nodes; ``r2`` from :func:`reconstructor_noise_gain`."""
    t = cfg.ncpa.ref_gain
    mags = np.asarray(t.r_magnitudes, dtype=float)
    rates = np.asarray(t.frame_rates_hz, dtype=float)
    shape = (mags.size, rates.size)
    out = {k: np.zeros(shape) for k in ("gain", "noise", "tiqsa", "track", "sigma")}
    ctrl, delay = cfg.loops.ref.controller, cfg.loops.ref.delay_frames
    for i, mag in enumerate(mags):
        for k, rate in enumerate(rates):
            var = float(np.mean(r2 @ ref_slope_variances(cfg, mag, rate)))
            model = GainModel(
                var, t.tiqsa_rms_nm * NM, t.tiqsa_corner_hz, t.ncpa_drift_nm_per_s * NM / rate, rate
            )
            g, (n, lk, tr) = optimal_gain(ctrl, delay, model, t.max_tiqsa_leak_nm * NM)
            for key, v in (("gain", g), ("noise", n), ("tiqsa", lk), ("track", tr)):
                out[key][i, k] = v
            out["sigma"][i, k] = math.sqrt(var)
    return GainTable(
        mags, rates, out["gain"], out["noise"], out["tiqsa"], out["track"], out["sigma"]
    )


def lookup_gain(product, r_magnitude: float, rate_hz: float, rate_rtol: float = 0.02) -> float:
    """The Ref gain for an NGS of ``r_magnitude`` at ``rate_hz`` from a ``ref_gain_lut``.

    The rate must be one of the table's (within ``rate_rtol``); the magnitude interpolates
    ``log g`` linearly, a star brighter than the first node takes the first node's gain (the
    seed's "≤ 17" convention), one fainter than the last node is refused."""
    mags = np.asarray(product.datasets["r_magnitude"].data, dtype=float)
    rates = np.asarray(product.datasets["frame_rate_hz"].data, dtype=float)
    gains = np.asarray(product.datasets["gain"].data, dtype=float)
    k = int(np.argmin(np.abs(rates - rate_hz)))
    if not math.isfinite(rate_hz) or abs(rates[k] - rate_hz) > rate_rtol * rates[k]:
        raise AxisOutOfRange(
            f"frame rate {rate_hz:g} Hz is not a node of the Ref gain table "
            f"({', '.join(f'{r:.4g}' for r in rates)} Hz)"
        )
    if not math.isfinite(r_magnitude) or r_magnitude > mags[-1] + 1e-9:
        raise AxisOutOfRange(
            f"R magnitude {r_magnitude:g} is fainter than the table's last node {mags[-1]:g}"
        )
    m = max(float(r_magnitude), float(mags[0]))
    return float(np.exp(np.interp(m, mags, np.log(gains[:, k]))))
