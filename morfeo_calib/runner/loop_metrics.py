"""Running accumulators of the closed loop's metrics: memory independent of the run length.

The loop's figures need whole time series only in principle; each is kept as what its
metric needs:

* :class:`QuarterGrowth` — RMS of the last quarter of a series of planned length over the
  RMS of its first quarter (two sums; the planned length fixes the quarters);
* :class:`WelchPSD` — Welch's averaged periodogram (Hann window, half-overlapping
  segments, constant detrend, one-sided density [unit²/Hz]) accumulated segment by
  segment: the same estimate as ``scipy.signal.welch(x, fs, nperseg=min(n, nperseg),
  axis=0, detrend="constant")`` (the tests check it), holding one segment;
* :class:`DecimatedSeries` — a (time, value) series for the report's plot, exact up to
  ``capacity`` samples, then block-averaged by powers of two so that it never holds more
  than ``capacity``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import get_window


class QuarterGrowth:
    """RMS over the last quarter / RMS over the first quarter of a series of ``planned``
    samples pushed in order (:meth:`value`: inf if the series stopped short or a
    quarter is empty; 1 for a zero series)."""

    def __init__(self, planned: int) -> None:
        self.planned = int(planned)
        self.quarter = self.planned // 4
        self.count = 0
        self._first = 0.0
        self._last = 0.0

    def push(self, x: float) -> None:
        i = self.count
        if i < self.quarter:
            self._first += x * x
        if i >= self.planned - self.quarter:
            self._last += x * x
        self.count += 1

    def value(self) -> float:
        n = self.quarter
        if n == 0 or self.count < self.planned:
            return math.inf
        first = math.sqrt(self._first / n)
        last = math.sqrt(self._last / n)
        if first == 0.0:
            return 1.0 if last == 0.0 else math.inf
        return last / first


@dataclass(frozen=True, eq=False)
class PSD:
    """One-sided PSD per channel: ``frequency_hz`` (n_f,), ``psd`` (n_f, n_channels)."""

    frequency_hz: np.ndarray
    psd: np.ndarray


def _periodogram(seg: np.ndarray, win: np.ndarray) -> np.ndarray:
    """|rfft(detrended segment × window)|² (n_f, n_channels), unscaled."""
    x = (seg - seg.mean(axis=0)) * win[:, None]
    f = np.fft.rfft(x, axis=0)
    return f.real**2 + f.imag**2


class WelchPSD:
    """Welch PSD of a (sample, channel) series of ``planned`` samples at ``fs_hz``,
    accumulated as it comes (module docstring); segment length ``min(planned, nperseg)``."""

    def __init__(self, n_channels: int, fs_hz: float, planned: int, nperseg: int = 128) -> None:
        self.fs = float(fs_hz)
        self.nper = max(1, min(int(planned), int(nperseg)))
        self.step = self.nper - self.nper // 2
        self._buf = np.zeros((self.nper, int(n_channels)))
        self._sum = np.zeros((self.nper // 2 + 1, int(n_channels)))
        self.segments = 0
        self.count = 0
        self.finite = True

    def push(self, x: np.ndarray) -> None:
        self._buf[self.count % self.nper] = x
        self.count += 1
        if not np.all(np.isfinite(x)):
            self.finite = False
        if self.finite and self.count >= self.nper and (self.count - self.nper) % self.step == 0:
            self._sum += _periodogram(self._ordered(), get_window("hann", self.nper))
            self.segments += 1

    def _ordered(self) -> np.ndarray:
        """The held samples in time order (the last ``nper``, or all while fewer)."""
        if self.count < self.nper:
            return self._buf[: self.count]
        i = self.count % self.nper
        return np.concatenate([self._buf[i:], self._buf[:i]])

    def result(self, min_samples: int = 16) -> PSD | None:
        """The averaged one-sided density, or None (fewer than ``min_samples`` samples,
        or a non-finite one)."""
        if self.count < min_samples or not self.finite or self.fs <= 0:
            return None
        if self.segments:
            n, total = self.nper, self._sum / self.segments
        else:  # the run stopped before the first segment: one segment of what there is
            n = self.count
            total = _periodogram(self._ordered(), get_window("hann", n))
        win = get_window("hann", n)
        p = total / (self.fs * float(np.sum(win * win)))
        if n % 2:
            p[1:] *= 2.0
        else:
            p[1:-1] *= 2.0
        return PSD(frequency_hz=np.fft.rfftfreq(n, 1.0 / self.fs), psd=p)


class DecimatedSeries:
    """(time, value) samples, exact up to ``capacity`` of them; beyond, means of blocks of
    2^k consecutive samples, at most ``capacity`` blocks (the last one possibly partial)."""

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 2 or capacity % 2:
            raise ValueError(f"capacity must be even and ≥ 2, got {capacity}")
        self.capacity = int(capacity)
        self.block = 1
        self._t: list[float] = []
        self._v: list[float] = []
        self._pt = self._pv = 0.0
        self._pn = 0

    def push(self, t: float, v: float) -> None:
        self._pt += t
        self._pv += v
        self._pn += 1
        if self._pn < self.block:
            return
        self._t.append(self._pt / self.block)
        self._v.append(self._pv / self.block)
        self._pt = self._pv = 0.0
        self._pn = 0
        if len(self._t) == self.capacity:
            self._t = [0.5 * (a + b) for a, b in zip(self._t[::2], self._t[1::2], strict=True)]
            self._v = [0.5 * (a + b) for a, b in zip(self._v[::2], self._v[1::2], strict=True)]
            self.block *= 2

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        t, v = list(self._t), list(self._v)
        if self._pn:
            t.append(self._pt / self._pn)
            v.append(self._pv / self._pn)
        return np.asarray(t, dtype=float), np.asarray(v, dtype=float)
