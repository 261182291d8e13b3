"""LO loop gain from its own telemetry: pseudo-open loop, PSD, noise floor, optimal gain.

Seed Sec. "Gain Scheduling and Modal Control Strategy" (the LO loop is the one whose gains
are optimised online, to reject windshake) and "Tip-Tilt Temporal Filter Design" (gain
optimisation, Agapito et al. 2021, MNRAS 508, 1745). Pure functions, one mode at a time
(tip, tilt, LO focus); signs and transfer functions of :mod:`.analysis`.

Pseudo-open loop (POL)
    With the measurement ``e_m[k] = x[k] − (P c)[k] + n[k]`` and the applied commands
    ``c[k]``, ``P = z⁻ᵈ`` the loop's delay (:func:`~.transfer.delay_taps`, fractional
    allowed), the POL ``u[k] = e_m[k] + Σⱼ pⱼ c[k − j] = x[k] + n[k]`` is the disturbance
    plus the measurement noise — provided ``d`` is the loop's real delay
    (:func:`pseudo_open_loop`).

PSD and noise floor
    One-sided PSD of ``u`` by Welch (``scipy.signal.welch``, Hann window, half overlap,
    mean removed) [unit²/Hz]. The measurement noise is white: its PSD is the plateau the
    POL PSD reaches at high frequency, estimated as the mean over the top
    ``plateau_fraction`` of the band after rejecting bins above ``PLATEAU_CLIP`` × the
    band's median (narrow lines) (:func:`noise_floor`); the noise variance per frame is
    ``σ_n² = S_n · f_s/2``. The disturbance PSD is ``S_x = max(S_u − S_n, 0)``.

Predicted residual variance (true residual ``e = S x − N n``)
    ``J(g) = ∫₀^{f_s/2} |S(e^{j2πf/f_s}; g)|² S_x(f) df + σ_n² ‖N(g)‖₂²`` [unit²], the
    first term by the trapezoid rule on the PSD's frequencies, the second exact
    (:func:`~.analysis.noise_variance_gain`, equal to ``∫|N|² S_n df``). ``g`` scales the
    whole controller (its family: ``integrator(g)`` or the tip-tilt ``iir(g, zeros,
    poles)`` of fixed zeros and poles); gains in the controller's own units.

Constraint and search
    Only robust gains: a stable loop with ``‖S‖∞ < s_max`` (``validation.max_sensitivity_peak``,
    ESO: 2), from :func:`~.analysis.robust_gain_intervals` — which also bounds the margins:
    gain margin ≥ ``s_max/(s_max − 1)``, phase margin ≥ ``2 asin(1/(2 s_max))``. ``J`` is
    scanned on a log grid over every robust interval (kept inside its open ends by
    ``EDGE_RTOL``) and refined by bounded Brent minimisation around the best grid point.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.integrate import trapezoid
from scipy.optimize import minimize_scalar
from scipy.signal import lfilter, welch

from morfeo_calib.control.analysis import (
    ESO_SENSITIVITY_LIMIT,
    noise_variance_gain,
    rejection_transfer,
    robust_gain_intervals,
    sensitivity_peak,
)
from morfeo_calib.control.transfer import TransferFunction, delay_taps

#: Bins above this multiple of the plateau band's median are lines, not noise.
PLATEAU_CLIP = 3.0
#: Default share of the band (at its top) where the POL PSD is taken as the noise plateau.
PLATEAU_FRACTION = 0.25
#: Relative distance kept from the open ends of a robust interval (‖S‖∞ stays below s_max
#: by a margin a grid evaluation of |S| resolves).
EDGE_RTOL = 1e-3
#: Points of the log grid per robust interval.
N_SCAN = 96
#: Lowest gain scanned, relative to the interval's upper end, when it reaches down to 0.
LOW_GAIN_RATIO = 1e-4


def pseudo_open_loop(
    measurement: np.ndarray, command: np.ndarray, delay_frames: float
) -> np.ndarray:
    """POL ``e_m + z⁻ᵈ c`` [frame, …] (module docstring); the first ``ceil(d)`` frames
    miss the commands sent before the record and should be discarded."""
    e = np.asarray(measurement, dtype=float)
    c = np.asarray(command, dtype=float)
    if e.shape != c.shape:
        raise ValueError(f"measurement {e.shape} and command {c.shape} differ in shape")
    return e + lfilter(delay_taps(float(delay_frames)), [1.0], c, axis=0)


def welch_psd(
    x: np.ndarray, rate_hz: float, segment_frames: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(f [Hz], one-sided PSD [unit²/Hz])`` of ``x[frame]`` by Welch (module docstring);
    segments of ``segment_frames`` (default: an eighth of the record, a power of two)."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.size < 64 or not np.all(np.isfinite(x)):
        raise ValueError("a PSD needs a finite 1-D record of at least 64 frames")
    n = segment_frames or 2 ** max(5, int(math.floor(math.log2(x.size / 8))))
    f, p = welch(x, fs=rate_hz, nperseg=min(int(n), x.size), detrend="constant")
    return f, p


def noise_floor(
    f: np.ndarray, psd: np.ndarray, plateau_fraction: float = PLATEAU_FRACTION
) -> float:
    """White-noise PSD level [unit²/Hz] from the high-frequency plateau (module docstring)."""
    f = np.asarray(f, dtype=float)
    p = np.asarray(psd, dtype=float)
    if not 0 < plateau_fraction < 1:
        raise ValueError(f"plateau_fraction must be in (0, 1), got {plateau_fraction}")
    band = p[f >= (1.0 - plateau_fraction) * f[-1]]
    if band.size < 4:
        raise ValueError("too few PSD bins in the plateau band for a noise floor")
    kept = band[band <= PLATEAU_CLIP * np.median(band)]
    return float(np.mean(kept))


@dataclass(frozen=True)
class GainChoice:
    """The optimiser's answer for one mode; variances in unit² of the telemetry.

    ``gain`` in the controller's units; ``predicted_variance = turbulence_term +
    noise_term``; ``robust_band`` the robust interval holding the gain (open ends);
    ``sensitivity_peak`` ‖S‖∞ at the gain; ``noise_psd`` [unit²/Hz] and
    ``noise_variance`` [unit² per frame] the noise used.
    """

    gain: float
    predicted_variance: float
    turbulence_term: float
    noise_term: float
    robust_band: tuple[float, float]
    sensitivity_peak: float
    noise_psd: float
    noise_variance: float

    def to_dict(self) -> dict:
        return asdict(self)


def residual_variance(
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    f: np.ndarray,
    disturbance_psd: np.ndarray,
    noise_psd: float,
    gain: float,
) -> tuple[float, float]:
    """``(∫|S|² S_x df, σ_n² ‖N‖₂²)`` at controller ``gain`` (module docstring); +∞ when
    the loop is unstable."""
    k = gain / controller.gain
    nvg = noise_variance_gain(controller, delay_frames, k)
    if not math.isfinite(nvg):
        return math.inf, math.inf
    s = rejection_transfer(controller.scaled(k), delay_frames).frequency_response(f, rate_hz)
    turb = float(trapezoid(np.abs(s) ** 2 * disturbance_psd, f))
    return turb, noise_psd * 0.5 * rate_hz * nvg


def optimal_gain(
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    f: np.ndarray,
    disturbance_psd: np.ndarray,
    noise_psd: float,
    s_max: float = ESO_SENSITIVITY_LIMIT,
) -> GainChoice:
    """The robust gain minimising the predicted residual variance (module docstring).

    ``controller`` fixes the family (its gain is only the unit); ``f`` [Hz] from 0 to
    ``rate_hz/2`` with ``disturbance_psd`` [unit²/Hz] on it; ``noise_psd`` [unit²/Hz].
    """
    f = np.asarray(f, dtype=float)
    sx = np.asarray(disturbance_psd, dtype=float)
    if f.shape != sx.shape or f.ndim != 1 or np.any(~np.isfinite(sx)) or np.any(sx < 0):
        raise ValueError("disturbance_psd must be finite, non-negative, one value per frequency")
    if not (math.isfinite(noise_psd) and noise_psd >= 0):
        raise ValueError(f"noise_psd must be finite and ≥ 0, got {noise_psd!r}")
    bands = robust_gain_intervals(controller, delay_frames, s_max)
    if not bands:
        raise ValueError(f"no gain of this controller family gives ‖S‖∞ < {s_max:g}")

    def cost(g: float) -> float:
        t, n = residual_variance(controller, delay_frames, rate_hz, f, sx, noise_psd, g)
        return t + n

    best: tuple[float, float, tuple[float, float]] | None = None
    for lo, hi in bands:
        top = min(hi, 1e6 * controller.gain) * (1.0 - EDGE_RTOL)
        bottom = max(lo * (1.0 + EDGE_RTOL), top * LOW_GAIN_RATIO)
        if not top > bottom:
            continue
        grid = np.geomspace(bottom, top, N_SCAN)
        vals = np.array([cost(g) for g in grid])
        i = int(np.argmin(vals))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = minimize_scalar(
            lambda lg: cost(math.exp(lg)),
            bounds=(math.log(a), math.log(b)),
            method="bounded",
            options={"xatol": 1e-6},
        )
        g, v = (math.exp(res.x), float(res.fun)) if res.fun <= vals[i] else (grid[i], vals[i])
        if best is None or v < best[1]:
            best = (g, v, (lo, hi))
    if best is None:
        raise ValueError("the robust gain intervals are empty")
    g, _, band = best
    t, n = residual_variance(controller, delay_frames, rate_hz, f, sx, noise_psd, g)
    return GainChoice(
        gain=float(g),
        predicted_variance=t + n,
        turbulence_term=t,
        noise_term=n,
        robust_band=(float(band[0]), float(band[1])),
        sensitivity_peak=sensitivity_peak(controller, delay_frames, g / controller.gain),
        noise_psd=float(noise_psd),
        noise_variance=float(noise_psd * 0.5 * rate_hz),
    )


def gain_from_pol(
    pol: np.ndarray,
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    s_max: float = ESO_SENSITIVITY_LIMIT,
    segment_frames: int | None = None,
    plateau_fraction: float = PLATEAU_FRACTION,
) -> tuple[GainChoice, np.ndarray, np.ndarray]:
    """Welch PSD of one mode's POL record, its noise floor, the optimal robust gain:
    ``(choice, f [Hz], POL PSD [unit²/Hz])``."""
    f, p = welch_psd(pol, rate_hz, segment_frames)
    sn = noise_floor(f, p, plateau_fraction)
    return (
        optimal_gain(controller, delay_frames, rate_hz, f, np.maximum(p - sn, 0.0), sn, s_max),
        f,
        p,
    )
