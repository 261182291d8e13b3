"""LO integration time per NGS magnitude from the predicted residual variance (issue 31).

Seed Sec. "Integration Time Optimization": the LO integration time is chosen at
acquisition from the NGS magnitude, among integer multiples or sub-multiples of the HO
cycle (nominal 2 ms). Here the choice minimises the same predicted residual variance as
the gain optimiser (:mod:`.lo_gain`), each candidate time ``T`` at its own optimal robust
gain:

* loop rate ``1/T``; delay ``d(T) = 1 + t_lat/T`` frames: one frame of integration and a
  fixed latency ``t_lat`` (read-out, computation, DM), 2 ms by default — the seed's
  "3 frames at 1 kHz, about 2 at 500 Hz";
* disturbance PSD ``S_x(f)`` [rad²/Hz] on ``[0, 1/(2T)]`` (its part above the Nyquist
  frequency and the integration's boxcar average are neglected: windshake lives below a
  few Hz);
* measurement noise per frame ``σ_n²(T)`` [rad²] (e.g. the LO WFS's
  :func:`~morfeo_calib.sensors.noise.wfs_slope_noise` at frame rate ``1/T``), white:
  ``S_n = σ_n² · 2T``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from morfeo_calib.control.analysis import ESO_SENSITIVITY_LIMIT
from morfeo_calib.control.lo_gain import GainChoice, optimal_gain
from morfeo_calib.control.transfer import TransferFunction
from morfeo_calib.multirate.integration_time import HO_CYCLE_S, check_commensurate

#: Fixed latency [s] besides the frame's own integration (seed: 3 frames at 1 kHz).
FIXED_LATENCY_S = 2e-3
#: Frequency points of each candidate's PSD grid.
N_FREQUENCIES = 4097


def latency_delay_frames(t_int_s: float, fixed_latency_s: float = FIXED_LATENCY_S) -> float:
    """``1 + t_lat/T`` frames (module docstring)."""
    if not (t_int_s > 0 and fixed_latency_s >= 0):
        raise ValueError("integration time must be positive and latency non-negative")
    return 1.0 + fixed_latency_s / t_int_s


def allowed_integration_times(
    ho_cycle_s: float = HO_CYCLE_S, submultiples: int = 2, max_multiple: int = 5
) -> tuple[float, ...]:
    """``ho/k`` (k = ``submultiples`` … 2) and ``k·ho`` (k = 1 … ``max_multiple``) [s]:
    1, 2, 4, 6, 8, 10 ms for the nominal 2 ms cycle."""
    ts = [ho_cycle_s / k for k in range(submultiples, 1, -1)]
    ts += [k * ho_cycle_s for k in range(1, max_multiple + 1)]
    return tuple(check_commensurate(t, ho_cycle_s) for t in ts)


@dataclass(frozen=True)
class IntegrationChoice:
    """Best integration time ``t_int_s`` [s] and every candidate's optimal gain choice."""

    t_int_s: float
    choice: GainChoice
    candidates: tuple[tuple[float, GainChoice], ...]


def optimal_integration_time(
    disturbance_psd: Callable[[np.ndarray], np.ndarray],
    noise_variance: Callable[[float], float],
    controller: TransferFunction,
    times_s: Sequence[float] | None = None,
    s_max: float = ESO_SENSITIVITY_LIMIT,
    fixed_latency_s: float = FIXED_LATENCY_S,
) -> IntegrationChoice:
    """The candidate integration time of least predicted residual variance (module
    docstring); ``disturbance_psd(f)`` [rad²/Hz] (one axis), ``noise_variance(T)``
    [rad² per frame]."""
    times = tuple(times_s) if times_s is not None else allowed_integration_times()
    if not times:
        raise ValueError("no candidate integration time")
    rows = []
    for t in times:
        rate = 1.0 / t
        f = np.linspace(0.0, 0.5 * rate, N_FREQUENCIES)
        sn = float(noise_variance(t)) * 2.0 * t
        d = latency_delay_frames(t, fixed_latency_s)
        sx = np.asarray(disturbance_psd(f), dtype=float)
        rows.append((float(t), optimal_gain(controller, d, rate, f, sx, sn, s_max)))
    best = min(rows, key=lambda r: r[1].predicted_variance)
    return IntegrationChoice(best[0], best[1], tuple(rows))
