"""Multirate sensor fusion: the complementary filter of seed Appendix B, and a naive scheme.

Sensors and weights
-------------------
One fast sensor (index 0, period T_f = one frame) and N slow sensors i = 1…N with
periods N_i·T_f. Every sensor measures the tracking error e of the common modes plus
its own static bias (NCPA, anisoplanatism): y_f[k] = e[k] + b_f, and slow sensor i
delivers, at the last frame of each exposure of N_i frames, the exposure mean of e plus
b_i. N_i need not be an integer (6 ms against 4 ms: 1.5); it must be a ratio p/q
(:func:`period_ratio`): an exposure then ends inside a fast frame and is delivered at the
end of that frame, the beat period is lcm(p_i) fast frames. ``weights`` = (W_f, W_1, …,
W_N) are the normalised DC weights of the barycentric estimate of the tracking error
(seed Eq. (e ≈ …)): positive, summing to 1 (e.g. 1/3 each for a uniform NGS triplet).

Complementary filter (seed App. B)
----------------------------------
The slow sensors only feed a quasi-static offset o, integrated at the fast rate from
the zero-stuffed slow measurements (a slow integrator followed by a zero-order hold,
whose comb numerator 1 − z^{−N_i} cancels the slow integrator's pole):

    o[k]   = o[k−1] + g_track·( W_f·y_f[k] + Σᵢ W_i·N_i·y_i[k]·δᵢ[k] ),
    ε_f[k] = y_f[k] + o[k],          u = C_f(z)·ε_f,

δᵢ[k] = 1 on the frames where sensor i delivers, 0 otherwise. Equivalently
U(z) = C_f(z)/(1 − z⁻¹)·([(1 + g_track W_f) − z⁻¹]·y_f + Σᵢ g_track W_i N_i·y_i,stuffed),
the seed's shared double-integrator form.

Naive on-arrival scheme
-----------------------
At every frame the barycentric estimate over the sensors *delivering at that frame*
(weights renormalised over them) is fed to C_f: the fast sensor alone between slow
arrivals. It under-weights each slow sensor by roughly 1/N_i.

Differential tracking error
---------------------------
Let P = lcm(N_i) (lcm(p_i) for N_i = p_i/q_i) be the beat period (every window of P
consecutive frames holds P/N_i deliveries of sensor i). The differential tracking error
is the barycentric estimate of the tracking error averaged over one beat period,

    Δ = W_f·⟨y_f⟩_P + Σᵢ W_i·⟨y_i⟩_P,

⟨·⟩_P being the mean over the window (over the deliveries, for a slow sensor). For the
complementary filter the offset's increments over a beat period sum to g_track·P·Δ, so a
periodic steady state (static disturbance and biases) forces Δ = 0 exactly, whatever
the biases: the pointing settles on the weighted average of the sensors. The naive
scheme settles where the *frame* average of its renormalised estimates vanishes, and
leaves Δ ≠ 0 as soon as the biases differ.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from morfeo_calib.control.filters import DelayLine, DiscreteFilter
from morfeo_calib.control.transfer import TransferFunction

#: Tolerance on Σ weights = 1.
WEIGHT_SUM_TOL = 1e-6
#: Slow periods are fractions p/q of fast frames with q ≤ this (a beat period exists) …
MAX_PERIOD_DENOMINATOR = 1000
#: … within this relative tolerance (83.333… Hz against 500 Hz: 6.000000000000002).
PERIOD_RATIO_TOL = 1e-9


def _check(
    periods: Sequence[float], weights: Sequence[float], integer: bool = True
) -> tuple[tuple, np.ndarray]:
    per: tuple[float, ...]
    if integer:
        per = tuple(int(n) for n in periods)
        if any(n < 1 or n != p for n, p in zip(per, periods, strict=True)):
            raise ValueError(f"slow periods must be positive integers of frames, got {periods!r}")
    else:
        per = tuple(float(n) for n in periods)
        for n in per:
            period_ratio(n)  # ≥ 1 fast frame, and a ratio p/q: a beat period exists
    w = np.asarray(weights, dtype=float)
    if w.shape != (len(per) + 1,):
        raise ValueError(f"need {len(per) + 1} weights (fast first), got {w.shape}")
    if np.any(w <= 0) or abs(float(w.sum()) - 1.0) > WEIGHT_SUM_TOL:
        raise ValueError(f"weights must be positive and sum to 1, got {w.tolist()}")
    return per, w / w.sum()


class _Scheme:
    def __init__(
        self,
        fast_controller: TransferFunction,
        slow_periods_frames: Sequence[float],
        weights: Sequence[float],
        n_modes: int,
        integer: bool = True,
    ) -> None:
        self.slow_periods_frames, self.weights = _check(slow_periods_frames, weights, integer)
        self.n_modes = n_modes
        self._controller = DiscreteFilter(fast_controller, n_modes=n_modes)

    def _slow(self, y_slow: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
        if len(y_slow) != len(self.slow_periods_frames):
            raise ValueError(
                f"need one entry per slow sensor ({len(self.slow_periods_frames)}), "
                f"got {len(y_slow)}"
            )
        return [None if y is None else np.asarray(y, dtype=float) for y in y_slow]

    def reset(self) -> None:
        self._controller.reset()


class ComplementaryFilter(_Scheme):
    """The multirate complementary filter (module docstring), vectorised over modes.

    ``fast_controller`` is C_f (e.g. ``transfer.integrator(g_f)``), ``tracking_gain`` is
    g_track. :meth:`step` takes the fast measurement of the frame and, per slow sensor,
    its fresh measurement or ``None``; it returns the command u[k].

    ``slow_periods_frames`` are the period ratios ``N_i = T_i / T_f`` and need not be
    integers (incommensurate periods on a common base period, e.g. 6 ms / 4 ms = 1.5): a
    slow frame is fed at the first fast frame after its arrival, and over a beat period
    (lcm of the periods) sensor i delivers ``P_base / T_i`` frames, so its increments
    ``W_i N_i y_i`` sum to the same ``W_i·(beat in fast frames)·y_i`` as an integer
    ratio's: the DC balance Δ = 0 of the module docstring holds unchanged.
    """

    def __init__(
        self,
        fast_controller: TransferFunction,
        slow_periods_frames: Sequence[float],
        weights: Sequence[float],
        tracking_gain: float,
        n_modes: int = 1,
    ) -> None:
        super().__init__(fast_controller, slow_periods_frames, weights, n_modes, integer=False)
        if not (math.isfinite(tracking_gain) and tracking_gain > 0):
            raise ValueError(f"tracking gain must be positive, got {tracking_gain!r}")
        self.tracking_gain = float(tracking_gain)
        self.offset = np.zeros(n_modes)

    def reset(self) -> None:
        super().reset()
        self.offset[:] = 0.0

    def step(self, y_fast: np.ndarray, y_slow: Sequence[np.ndarray | None]) -> np.ndarray:
        y_f = np.asarray(y_fast, dtype=float)
        inc = self.weights[0] * y_f
        for w, n, y in zip(
            self.weights[1:], self.slow_periods_frames, self._slow(y_slow), strict=True
        ):
            if y is not None:
                inc = inc + w * n * y
        self.offset = self.offset + self.tracking_gain * inc
        return self._controller.step(y_f + self.offset)


class NaiveMultirate(_Scheme):
    """The naive on-arrival scheme (module docstring): same interface as the filter."""

    def __init__(
        self,
        fast_controller: TransferFunction,
        slow_periods_frames: Sequence[int],
        weights: Sequence[float],
        n_modes: int = 1,
    ) -> None:
        super().__init__(fast_controller, slow_periods_frames, weights, n_modes)

    def step(self, y_fast: np.ndarray, y_slow: Sequence[np.ndarray | None]) -> np.ndarray:
        acc = self.weights[0] * np.asarray(y_fast, dtype=float)
        w_tot = self.weights[0]
        for w, y in zip(self.weights[1:], self._slow(y_slow), strict=True):
            if y is not None:
                acc = acc + w * y
                w_tot += w
        return self._controller.step(acc / w_tot)


# ------------------------------------------------------------------ simulation


@dataclass(frozen=True)
class MultirateRun:
    """Time series of a multirate run; ``slow[frame, i, mode]`` is NaN between deliveries."""

    residual: np.ndarray
    command: np.ndarray
    fast: np.ndarray
    slow: np.ndarray


def period_ratio(n: float) -> Fraction:
    """A slow sensor's period in fast frames as an exact fraction ``p/q`` (≥ 1): the
    delivery pattern repeats after ``p`` fast frames (``q`` slow frames). A ratio that
    is no fraction with a denominator ≤ ``MAX_PERIOD_DENOMINATOR`` (within
    ``PERIOD_RATIO_TOL``) is refused: its deliveries never repeat."""
    x = float(n)
    if not (math.isfinite(x) and x >= 1 - 1e-12):
        raise ValueError(f"slow period must be ≥ 1 fast frame, got {n!r}")
    r = Fraction(x).limit_denominator(MAX_PERIOD_DENOMINATOR)
    if abs(float(r) - x) > PERIOD_RATIO_TOL * x or r < 1:
        raise ValueError(
            f"slow period {n!r} fast frames is not a ratio p/q with q ≤ "
            f"{MAX_PERIOD_DENOMINATOR}: the sensors share no beat period"
        )
    return r


class _SlowExposure:
    """The exposures of one slow sensor on the fast clock (:func:`simulate_multirate`).

    Fast frame k spans [k, k + 1) (fast-frame units) with a constant residual e[k];
    exposure j spans [j·N, (j + 1)·N), N = ``period`` (a fraction ≥ 1), and its frame is
    the time-weighted mean of e over it. It is delivered to the fusion step of the fast
    frame in which it ends (the first fusion step after its arrival; for an integer N
    the frame k with (k + 1) mod N = 0).
    """

    def __init__(self, period: Fraction, n_modes: int) -> None:
        self.period = period
        self.end = period  # end of the current exposure
        self.acc = np.zeros(n_modes)  # ∫ e dt over the current exposure so far

    def add(self, k: int, e: np.ndarray) -> np.ndarray | None:
        """Frame ``k``'s residual ``e``; the mean of the exposure ending in it, or None."""
        if self.end > k + 1:
            self.acc = self.acc + e
            return None
        head = float(self.end - k)  # part of frame k inside the ending exposure
        mean = (self.acc + head * e) / float(self.period)
        self.acc = (1.0 - head) * e
        self.end += self.period
        return mean


def simulate_multirate(
    scheme: ComplementaryFilter | NaiveMultirate,
    disturbance: np.ndarray,
    biases: np.ndarray,
    delay_frames: float,
    n_frames: int,
) -> MultirateRun:
    """Close ``scheme`` on the plant z⁻ᵈ, ``d = delay_frames`` fast frames (≥ 1; a
    fractional delay by the one rule of :func:`~morfeo_calib.control.transfer.delay_taps`,
    through the runner's :class:`~morfeo_calib.control.filters.DelayLine`).

    ``disturbance`` is the disturbance per mode (static, shape ``(n_modes,)``) or per
    frame ``[frame, mode]``; ``biases[sensor, mode]`` the static sensor biases, fast
    sensor first. Residual e[k] = x[k] − (z⁻ᵈ u)[k]; the fast sensor measures e[k] + b_f;
    slow sensor i the mean of e over each exposure of N_i fast frames plus b_i, delivered
    to the fusion step of the frame in which the exposure ends (:class:`_SlowExposure`:
    for an integer N_i at frames k with (k + 1) mod N_i = 0; a rational N_i = p/q, as the
    complementary filter allows, weights the frames an exposure covers by their overlap —
    the fast clock's view of a runner whose slow exposures end between fast frames).
    """
    line = DelayLine(float(delay_frames), scheme.n_modes)  # refuses d < 1
    nm = scheme.n_modes
    per = scheme.slow_periods_frames
    x = np.asarray(disturbance, dtype=float)
    x = np.broadcast_to(x, (n_frames, nm)) if x.ndim <= 1 else x
    if x.shape != (n_frames, nm):
        raise ValueError(f"disturbance must be ({nm},) or ({n_frames}, {nm})")
    b = np.asarray(biases, dtype=float).reshape(len(per) + 1, -1)
    b = np.broadcast_to(b, (len(per) + 1, nm))
    slow = [_SlowExposure(period_ratio(n), nm) for n in per]
    e_out = np.empty((n_frames, nm))
    u_out = np.empty((n_frames, nm))
    yf_out = np.empty((n_frames, nm))
    ys_out = np.full((n_frames, len(per), nm), np.nan)
    acting = np.zeros(nm)  # (z⁻ᵈ u)[k]: what the delay line applies during frame k
    for k in range(n_frames):
        e = x[k] - acting
        y_f = e + b[0]
        y_s: list[np.ndarray | None] = []
        for i, sensor in enumerate(slow):
            mean = sensor.add(k, e)
            y = None if mean is None else mean + b[i + 1]
            if y is not None:
                ys_out[k, i] = y
            y_s.append(y)
        u = scheme.step(y_f, y_s)
        acting = line.push(u)
        e_out[k], u_out[k], yf_out[k] = e, u, y_f
    return MultirateRun(e_out, u_out, yf_out, ys_out)


def beat_period_frames(slow_periods_frames: Sequence[float]) -> int:
    """P [fast frames], the period of the delivery pattern: lcm(N_i) for integers; for
    rational N_i = p_i/q_i (:func:`period_ratio`, reduced) lcm(p_i), the shortest whole
    number of fast frames holding a whole number (P/N_i) of exposures of every sensor."""
    ratios = [period_ratio(n) for n in slow_periods_frames]
    return math.lcm(*(r.numerator for r in ratios)) if ratios else 1


def differential_tracking_error(
    run: MultirateRun, weights: Sequence[float], slow_periods_frames: Sequence[float]
) -> np.ndarray:
    """Δ per mode over the last beat period of ``run`` (module docstring; rational
    periods as :func:`beat_period_frames`: the window holds P/N_i deliveries of sensor i)."""
    per, w = _check(slow_periods_frames, weights, integer=False)
    p = beat_period_frames(per)
    if run.fast.shape[0] < p:
        raise ValueError(f"the run is shorter than one beat period ({p} frames)")
    out = w[0] * run.fast[-p:].mean(axis=0)
    for i in range(len(per)):
        out = out + w[i + 1] * np.nanmean(run.slow[-p:, i], axis=0)
    return out
