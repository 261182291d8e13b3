"""Time-domain simulation of a controller closing the loop on a pure-delay plant.

Frame k, per mode (signs as in :mod:`morfeo_calib.control.analysis`):

    y[k]   = Σⱼ pⱼ·c[k−j]          correction seen by the WFS (P = z⁻ᵈ, transfer.delay)
    e[k]   = x[k] − y[k]           residual (x: disturbance)
    e_m[k] = e[k] + n[k]           measurement (n: measurement noise)
    c[k]   = F(z){s[k]·e_m[k]}     command (F: the controller, s: optional gain scale)

With an integer delay d ≥ 1 the correction depends on past commands only; a delay
below one frame (d = 0, or fractional d < 1) makes the loop algebraic, and the frame is
solved exactly for e[k]. The stationary response to x = sin(ωk) is then |S(e^{jω})|
times the input amplitude, which :func:`sinusoid_rejection` measures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from morfeo_calib.control.analysis import closed_loop_poles
from morfeo_calib.control.filters import DiscreteFilter
from morfeo_calib.control.transfer import TransferFunction, delay

#: Refuse simulations longer than this (a loop too close to instability to settle).
MAX_FRAMES = 2_000_000


@dataclass(frozen=True)
class ClosedLoopRun:
    """Time series ``[frame, mode]`` of one closed-loop simulation."""

    residual: np.ndarray
    measurement: np.ndarray
    command: np.ndarray
    correction: np.ndarray


def _as_2d(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"{what} must be [frame] or [frame, mode]")
    return x


def simulate_closed_loop(
    controller: TransferFunction,
    delay_frames: float,
    disturbance: np.ndarray,
    noise: np.ndarray | None = None,
    gain_scale: np.ndarray | None = None,
) -> ClosedLoopRun:
    """Run the loop on ``disturbance[frame, mode]`` from rest (all states zero).

    ``noise`` (same shape) is added to the measurement; ``gain_scale[frame]`` multiplies
    the controller input frame by frame (e.g. ``filters.gain_ramp(1, N, n_frames)``
    for a progressive closure; 1 = the nominal controller).
    """
    x = _as_2d(disturbance, "disturbance")
    n_frames, n_modes = x.shape
    nz = np.zeros_like(x) if noise is None else _as_2d(noise, "noise")
    if nz.shape != x.shape:
        raise ValueError(f"noise {nz.shape} and disturbance {x.shape} differ in shape")
    s = np.ones(n_frames) if gain_scale is None else np.asarray(gain_scale, dtype=float)
    if s.shape != (n_frames,):
        raise ValueError(f"gain_scale must have one entry per frame ({n_frames})")
    ctrl = DiscreteFilter(controller, n_modes=n_modes)
    plant = DiscreteFilter(delay(delay_frames), n_modes=n_modes)
    p0 = plant.direct_gain
    b0 = ctrl.direct_gain
    e_out = np.empty_like(x)
    c_out = np.empty_like(x)
    y_out = np.empty_like(x)
    for k in range(n_frames):
        yf = plant.free_response()
        beta = s[k] * b0
        den = 1.0 + p0 * beta
        if np.any(den == 0.0):
            raise ValueError(f"algebraic loop is ill-posed at frame {k} (1 + p₀·g·b₀ = 0)")
        e = (x[k] - yf - p0 * (beta * nz[k] + ctrl.free_response())) / den
        c = ctrl.step(s[k] * (e + nz[k]))
        y_out[k] = plant.step(c)
        e_out[k] = e
        c_out[k] = c
    return ClosedLoopRun(e_out, e_out + nz, c_out, y_out)


def settling_frames(
    controller: TransferFunction, delay_frames: float, tolerance: float = 1e-10
) -> int:
    """Frames after which the slowest closed-loop transient has decayed by ``tolerance``."""
    poles = closed_loop_poles(controller, delay_frames)
    r = float(np.max(np.abs(poles))) if poles.size else 0.0
    if r >= 1.0:
        raise ValueError(f"the closed loop is unstable (pole modulus {r:.6g})")
    order = max(poles.size, 1)
    if r == 0.0:
        return order
    return order + math.ceil(math.log(tolerance) / math.log(r))


def fit_sinusoid_amplitude(
    signal: np.ndarray, frequency_hz: float | np.ndarray, rate_hz: float
) -> np.ndarray:
    """Least-squares amplitude of a sinusoid of known frequency in ``signal[frame, mode]``.

    ``frequency_hz`` is one frequency, or one per mode. The model a·cos + b·sin is fitted
    (no constant: the sinusoidal steady state of a linear loop has none); returns √(a²+b²).
    """
    y = _as_2d(signal, "signal")
    f = np.broadcast_to(np.asarray(frequency_hz, dtype=float), (y.shape[1],))
    k = np.arange(y.shape[0])
    out = np.empty(y.shape[1])
    for m in range(y.shape[1]):
        ph = 2.0 * np.pi * f[m] / rate_hz * k
        basis = np.stack([np.cos(ph), np.sin(ph)], axis=1)
        coef, *_ = np.linalg.lstsq(basis, y[:, m], rcond=None)
        out[m] = math.hypot(*coef)
    return out


def sinusoid_rejection(
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    frequencies_hz: Sequence[float],
    n_periods: int = 20,
    min_window_frames: int = 2000,
    tolerance: float = 1e-10,
) -> np.ndarray:
    """Measured steady-state |e|/|x| for unit sinusoidal disturbances at each frequency.

    All frequencies run at once (one mode each). The first :func:`settling_frames`
    frames are discarded; the amplitude is then fitted over a window of at least
    ``n_periods`` periods of the lowest frequency and ``min_window_frames`` frames.
    Frequencies must lie in (0, rate_hz/2).
    """
    f = np.asarray(frequencies_hz, dtype=float)
    if f.ndim != 1 or f.size == 0 or np.any(f <= 0) or np.any(f >= rate_hz / 2):
        raise ValueError("frequencies must be a non-empty list in (0, rate_hz/2)")
    n_settle = settling_frames(controller, delay_frames, tolerance)
    n_win = max(min_window_frames, math.ceil(n_periods * rate_hz / float(np.min(f))))
    n_frames = n_settle + n_win
    if n_frames > MAX_FRAMES:
        raise ValueError(f"{n_frames} frames needed (settling {n_settle}); more than {MAX_FRAMES}")
    k = np.arange(n_frames)[:, None]
    x = np.sin(2.0 * np.pi * f[None, :] / rate_hz * k)
    run = simulate_closed_loop(controller, delay_frames, x)
    return fit_sinusoid_amplitude(run.residual[n_settle:], f, rate_hz)
