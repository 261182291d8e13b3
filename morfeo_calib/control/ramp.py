"""Closure gain ramps designed so that the ramped transient never exceeds the abrupt one.

Seed Sec. "Gain Scheduling and Modal Control Strategy": a gain-scheduling strategy
(ramping up gains) eases the transition from open to closed loop. The ramp multiplies the
controller's *input* (:class:`~morfeo_calib.control.filters.DiscreteFilter`), so the
command built so far is kept. A linear ramp is not harmless for every controller: the
MORFEO tip-tilt IIR (poles 1 and 0.995) keeps integrating through its slow pole while the
gain is low, and a 100-frame linear ramp raises the peak correction of a step
disturbance present at closure from 1.300 to 1.333 (1.37 → 1.46 inside the multirate
complementary filter) — the ramp then worsens the transient it should soften.

:func:`design_ramp` therefore picks, per loop, the gentlest ramp that does not: among a
raised-cosine ramp ``g[k] = (1 − cos(πk/N))/2`` (smooth at both ends) and a linear one,
of lengths ``N`` from the configured ``closure_ramp_frames`` down to 1, the longest whose
step-response peak (:func:`step_peak`, the loop closed on its own plant ``z^−d`` with the
one delay rule, by the runner's own filter and delay line) is not above the abrupt
closure's; the raised cosine wins at equal length. ``N = 0`` (abrupt) when none is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.control.analysis import closed_loop_radius
from morfeo_calib.control.filters import DelayLine, DiscreteFilter
from morfeo_calib.control.transfer import TransferFunction

#: Ramp shapes tried, in order of preference at equal length.
SHAPES = ("raised_cosine", "linear")
#: Frames simulated after the ramp to find the step response's peak (at least).
SETTLE_FRAMES = 1500
#: At most this many frames of ten closed-loop time constants.
MAX_FRAMES = 200_000


def ramp_shape(shape: str, n_frames: int) -> np.ndarray:
    """The gain of frames ``0 … N`` (``N + 1`` values, the last 1): ``raised_cosine`` or
    ``linear``; ``[1.0]`` for ``N = 0``."""
    if n_frames < 0:
        raise ValueError(f"ramp length must be ≥ 0 frames, got {n_frames}")
    if n_frames == 0:
        return np.ones(1)
    k = np.arange(n_frames + 1, dtype=float) / n_frames
    if shape == "raised_cosine":
        return 0.5 - 0.5 * np.cos(math.pi * k)
    if shape == "linear":
        return k
    raise ValueError(f"unknown ramp shape {shape!r}; known: {SHAPES}")


def step_peaks(controller: TransferFunction, delay_frames: float, ramps) -> np.ndarray:
    """Peak of the correction (``z^−d`` of the command) for a unit step disturbance
    present when the loop closes, for each of ``ramps`` (1 = no overshoot; ``inf`` for an
    unstable loop). All ramps run at once as channels of one filter, long enough to
    settle: :data:`SETTLE_FRAMES` or ten closed-loop time constants after the longest."""
    ramps = [np.asarray(r, float).ravel() for r in ramps]
    radius = closed_loop_radius(controller, delay_frames)
    if not radius < 1.0:
        return np.full(len(ramps), math.inf)
    tau = -1.0 / math.log(radius) if radius > 0 else 1.0
    n = max(r.size for r in ramps) + int(max(SETTLE_FRAMES, min(10.0 * tau, MAX_FRAMES)))
    table = np.ones((n, len(ramps)))
    for j, r in enumerate(ramps):
        table[: r.size, j] = r
    ctl = DiscreteFilter(controller, n_modes=len(ramps))
    line = DelayLine(delay_frames, (len(ramps),))
    correction = np.zeros(len(ramps))
    peak = np.zeros(len(ramps))
    for k in range(n):
        correction = line.push(ctl.step(table[k] * (1.0 - correction)))
        peak = np.maximum(peak, correction)
    return peak


def step_peak(controller: TransferFunction, delay_frames: float, ramp) -> float:
    """:func:`step_peaks` of one ramp."""
    return float(step_peaks(controller, delay_frames, [ramp])[0])


@dataclass(frozen=True)
class RampDesign:
    """The chosen ramp and the figures behind it."""

    ramp: np.ndarray
    shape: str
    n_frames: int
    abrupt_peak: float
    ramped_peak: float
    requested_frames: int

    def to_json(self) -> dict:
        return {
            "shape": self.shape,
            "n_frames": self.n_frames,
            "requested_frames": self.requested_frames,
            "abrupt_peak": self.abrupt_peak,
            "ramped_peak": self.ramped_peak,
        }


def design_ramp(controller: TransferFunction, delay_frames: float, max_frames: int) -> RampDesign:
    """The gentlest ramp of at most ``max_frames`` frames whose step peak does not exceed
    the abrupt closure's (module docstring)."""
    candidates = [(shape, n) for n in _lengths(max_frames) for shape in SHAPES]
    ramps = [np.ones(1)] + [ramp_shape(shape, n) for shape, n in candidates]
    peaks = step_peaks(controller, delay_frames, ramps)
    abrupt = float(peaks[0])
    for (shape, n), ramp, peak in zip(candidates, ramps[1:], peaks[1:], strict=True):
        if peak <= abrupt * (1.0 + 1e-9):
            return RampDesign(ramp, shape, n, abrupt, float(peak), max_frames)
    return RampDesign(np.ones(1), "abrupt", 0, abrupt, abrupt, max_frames)


def _lengths(max_frames: int) -> list[int]:
    """Candidate lengths, longest first: every length down to 20 frames in steps of about
    5 %, then every frame to 1."""
    out, n = [], int(max_frames)
    while n > 20:
        out.append(n)
        n = min(n - 1, int(n * 0.95))
    out += list(range(min(n, max_frames), 0, -1))
    return out
