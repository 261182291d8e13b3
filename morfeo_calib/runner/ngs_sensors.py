"""Multirate NGS WFS bank of the runner: each sensor integrates over its own frame period.

The bank steps at its clock rate ``f_c``: the HO rate ``f_HO`` (frame ``k`` at
``t_k = k / f_HO``), or for a LO loop with sensors faster than the HO loop a multiple of
it (:func:`ticks_per_ho_frame`: the runner then ticks several times per HO frame). An NGS
WFS of frame rate ``f_i`` integrates over ``N_i = f_c / f_i`` ticks (an integer: the
seed's rule that NGS integration times are multiples or sub-multiples of the HO cycle;
LOWFS1/2 of mini: 1, LOWFS3: 2, REFWFS1/2/3: 5, 6, 12) and *delivers* at the end of
tick ``k`` when ``(k + 1) mod N_i = 0``: its frame is the mean of the geometric slopes [rad, lenslet
axes] of those ``N_i`` frames, read once through
:meth:`~morfeo_calib.runner.physical_model.PhysicalModel.read` (noise drawn at the
sensor's own integration time ``1/f_i``). An inhibited sensor (NGS lost) delivers
nothing.

A loop that runs at its own cycle consumes, at each cycle, the frames that arrived since
its last cycle: :meth:`NGSSensorBank.take` returns the *validity pattern* (config order:
True for a sensor with a fresh frame) and the stacked latest frames (zeros where not
fresh), what the RTC hands to the look-up table's selector.

A *forced pattern* (:meth:`NGSSensorBank.force`, the gate's way of exercising every
look-up-table pattern in closed loop) masks sensors for this bank only: a masked sensor
is treated as lost (its frames are dropped, :meth:`valid` reports it invalid), the
others run as usual.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.runner.physical_model import PhysicalModel


def frame_periods(rates_hz, ho_rate_hz: float) -> list[int]:
    """HO frames per NGS frame, ``f_HO / f_i`` rounded; an error if not an integer."""
    out = []
    for r in rates_hz:
        n = ho_rate_hz / float(r)
        if abs(n - round(n)) > 1e-6 * n or round(n) < 1:
            raise ValueError(
                f"NGS frame rate {float(r):g} Hz is not a sub-multiple of the HO rate "
                f"{ho_rate_hz:g} Hz"
            )
        out.append(int(round(n)))
    return out


class NGSSensorBank:
    """Integrating NGS WFSs of one loop (module docstring); ``names`` in config order."""

    def __init__(self, pm: PhysicalModel, names: list[str], ho_rate_hz: float) -> None:
        self.pm = pm
        self.names = list(names)
        rates = [pm.wfs_by_name(n).config.frame_rate_hz for n in self.names]
        self.periods = frame_periods(rates, ho_rate_hz)
        self._slices = [pm.slope_slices[n] for n in self.names]
        sizes = [s.stop - s.start for s in self._slices]
        edges = np.cumsum([0] + sizes)
        self.rows = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        self.n_slopes = int(edges[-1])
        self._acc = [np.zeros(n) for n in sizes]
        self._n = [0] * len(self.names)
        self._latest = np.zeros(self.n_slopes)
        self._fresh = [False] * len(self.names)
        self.frame = 0
        self.mask = (True,) * len(self.names)

    def force(self, pattern=None) -> None:
        """Mask the sensors that ``pattern`` (config order) marks False (module docstring);
        ``None`` unmasks all."""
        p = (True,) * len(self.names) if pattern is None else tuple(bool(v) for v in pattern)
        if len(p) != len(self.names):
            raise ValueError(f"a pattern of {len(p)} sensors for {self.names}")
        self.mask = p

    def valid(self) -> tuple[bool, ...]:
        """Sensors not inhibited (their NGS is tracked) nor masked by a forced pattern."""
        return tuple(
            m and not self.pm.wfs_by_name(n).inhibited
            for n, m in zip(self.names, self.mask, strict=True)
        )

    def integrate(self, geometric: np.ndarray) -> None:
        """Add HO frame ``self.frame``'s geometric slopes (full vector); deliver those due."""
        k = self.frame
        for i, (name, sl) in enumerate(zip(self.names, self._slices, strict=True)):
            self._acc[i] += geometric[sl]
            self._n[i] += 1
            if (k + 1) % self.periods[i] == 0:
                if self.mask[i] and not self.pm.wfs_by_name(name).inhibited:
                    full = np.zeros_like(geometric)
                    full[sl] = self._acc[i] / self._n[i]
                    self._latest[self.rows[i]] = self.pm.read(full, wfs_names=[name])
                    self._fresh[i] = True
                self._acc[i][:] = 0.0
                self._n[i] = 0
        self.frame += 1

    def take(self) -> tuple[tuple[bool, ...], np.ndarray]:
        """(validity pattern, stacked frames [rad]) of the frames delivered since last call."""
        pattern = tuple(self._fresh)
        s = np.where(np.repeat(pattern, [r.stop - r.start for r in self.rows]), self._latest, 0.0)
        self._fresh = [False] * len(self.names)
        return pattern, s


def ticks_per_ho_frame(rates_hz, ho_rate_hz: float) -> int:
    """Runner ticks per HO frame for NGS rates up to integer multiples of the HO rate: the
    lcm of ``f_i / f_HO`` over the rates above ``f_HO`` (1 when none is: the runner ticks
    at the HO rate). A LO WFS or loop at 1 kHz beside a 500 Hz HO loop (seed Sec.
    "Integration Time Optimization": 1 ms for bright NGSs, integration times that are
    multiples *or sub-multiples* of the HO cycle) needs 2 ticks per HO frame."""
    m = 1
    for r in rates_hz:
        n = float(r) / ho_rate_hz
        if n <= 1 + 1e-6:
            continue
        if abs(n - round(n)) > 1e-6 * n:
            raise ValueError(
                f"NGS rate {float(r):g} Hz is faster than the HO rate {ho_rate_hz:g} Hz but "
                "not an integer multiple of it"
            )
        m = math.lcm(m, int(round(n)))
    return m


def cycle_period(loop_rate_hz: float, ho_rate_hz: float) -> int:
    """HO frames per cycle of a loop running at ``loop_rate_hz`` (integer, ≥ 1)."""
    return frame_periods([loop_rate_hz], ho_rate_hz)[0] if math.isfinite(loop_rate_hz) else 1


def forced_pattern_at(schedule, frame: int):
    """The pattern of ``schedule`` (``[(first HO frame, pattern), ...]``, increasing frames)
    in force at ``frame``; ``None`` (no forcing) before its first segment or without one."""
    current = None
    for start, pattern in schedule or ():
        if frame >= int(start):
            current = None if pattern is None else tuple(bool(v) for v in pattern)
        else:
            break
    return current


class PatternSchedule:
    """A forced-pattern schedule (``[(first HO frame, pattern), ...]``) that also keeps, when
    ``record`` is set, the geometric (noise-free, DM included) slopes of its loop's sensors
    at every HO frame — the runner's truth of what each pattern's loop leaves."""

    def __init__(self, segments, record: bool = False) -> None:
        self.segments = [(int(a), None if p is None else tuple(bool(v) for v in p))
                         for a, p in segments]  # fmt: skip
        self.record = record
        self.frames: list[int] = []
        self.slopes: list[np.ndarray] = []

    def at(self, frame: int):
        return forced_pattern_at(self.segments, frame)

    def observe(self, frame: int, bank: NGSSensorBank, geometric: np.ndarray) -> None:
        if self.record:
            self.frames.append(int(frame))
            self.slopes.append(np.concatenate([geometric[s] for s in bank._slices]))
