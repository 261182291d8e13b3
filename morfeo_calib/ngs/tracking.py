"""Closed-loop spot monitoring of an NGS WFS: rolling buffer, window shrink, loss detector.

Seed Sec. "Wavefront Sensor Slope Computation": a rolling buffer of about ten frames
(adapted to the signal-to-noise) is averaged and fitted (:func:`~morfeo_calib.ngs.
acquisition.fit_spot`) to follow the co-added spot; the computation window starts large
and shrinks to its final size over a few tenths of a second; a lost or drifting spot
triggers a re-acquisition.

:class:`SpotTracker` takes frames one by one (:meth:`SpotTracker.push`). Every time its
buffer holds ``n`` frames it fits their mean inside the current window (a square of
``window_px`` pixels centred on the tracked centre) and:

* adapts ``n`` so that the buffered fit reaches ``target_snr``:
  ``n = ⌈(target_snr / SNR₁)²⌉`` within [``buffer_min``, ``buffer_max``], ``SNR₁`` the
  single-frame SNR implied by the last fit (``SNR_n / √n``);
* shrinks the window linearly from ``window_initial_px`` to ``window_final_px`` over
  ``shrink_s`` seconds of tracking;
* declares an evaluation *bad* when the fit is invalid, the flux falls below
  ``loss_flux_fraction`` of the reference flux (the median of the first good
  evaluations), or the centre jumps by more than half the window; after
  ``loss_evaluations`` bad evaluations in a row the spot is **lost**: the window returns
  to its initial size over the whole frame, the buffer restarts, and the next good fit is
  a **re-acquisition** (the shrink starts again).

Events (:class:`TrackerEvent`) report each evaluation's time, state, centre and window.
Coordinates in pixels from the frame's centre, as in :mod:`morfeo_calib.ngs.acquisition`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.ngs.acquisition import fit_spot


@dataclass(frozen=True)
class TrackerSettings:
    """The tracker's parameters (module docstring); sizes in pixels, times in s."""

    buffer_min: int = 4
    buffer_max: int = 40
    buffer_initial: int = 10
    target_snr: float = 30.0
    window_initial_px: int = 28
    window_final_px: int = 10
    shrink_s: float = 0.3
    loss_flux_fraction: float = 0.3
    loss_evaluations: int = 2
    reference_evaluations: int = 3

    def __post_init__(self) -> None:
        if not 1 <= self.buffer_min <= self.buffer_initial <= self.buffer_max:
            raise ValueError("buffer sizes must satisfy 1 ≤ min ≤ initial ≤ max")
        if not 4 <= self.window_final_px <= self.window_initial_px:
            raise ValueError("windows must satisfy 4 ≤ final ≤ initial pixels")
        if self.shrink_s < 0 or not 0 < self.loss_flux_fraction < 1:
            raise ValueError("shrink time ≥ 0 and 0 < loss_flux_fraction < 1 required")


@dataclass(frozen=True)
class TrackerEvent:
    """One evaluation: time [s], state (``tracking``, ``bad``, ``lost``, ``reacquired``),
    centre [pixels] (``None`` when not found), window [pixels], buffer length, flux SNR."""

    time_s: float
    state: str
    x: float | None
    y: float | None
    window_px: int
    buffer: int
    snr: float


@dataclass
class SpotTracker:
    """The monitor of one NGS WFS (module docstring). ``frame_rate_hz`` of the frames
    pushed, ``expected_fwhm_px`` of the spot, ``read_noise_e`` of one co-added frame."""

    frame_rate_hz: float
    expected_fwhm_px: float
    read_noise_e: float
    settings: TrackerSettings = field(default_factory=TrackerSettings)

    def __post_init__(self) -> None:
        self.events: list[TrackerEvent] = []
        self._buffer: list[np.ndarray] = []
        self._n = self.settings.buffer_initial
        self._frames = 0
        self._centre: tuple[float, float] | None = None
        self._tracking_since: float | None = None
        self._bad = 0
        self._fluxes: list[float] = []
        self._lost = True  # the first good fit acquires
        self._ever = False

    @property
    def time_s(self) -> float:
        return self._frames / self.frame_rate_hz

    def window_px(self) -> int:
        """The current window's side: initial while acquiring or lost, shrinking while
        tracking (kept even/odd as the frame, so it centres on a pixel grid)."""
        s = self.settings
        if self._lost or self._tracking_since is None:
            return s.window_initial_px
        frac = (
            1.0 if s.shrink_s == 0 else min((self.time_s - self._tracking_since) / s.shrink_s, 1.0)
        )
        w = s.window_initial_px - (s.window_initial_px - s.window_final_px) * frac
        return max(int(round(w)), s.window_final_px)

    def push(self, frame: np.ndarray) -> TrackerEvent | None:
        """Add one frame; the event of the evaluation it completes, if any."""
        self._frames += 1
        self._buffer.append(np.asarray(frame, float))
        if len(self._buffer) < self._n:
            return None
        mean = np.mean(self._buffer, axis=0)
        n = len(self._buffer)
        self._buffer = []
        event = self._evaluate(mean, n)
        self.events.append(event)
        return event

    def _cut(self, image: np.ndarray, w: int) -> tuple[np.ndarray, float, float]:
        """The ``w × w`` window around the tracked centre (whole frame when lost) and the
        offset of the window's centre from the frame's centre [pixels]."""
        ny, nx = image.shape
        if self._lost or self._centre is None or w >= min(nx, ny):
            return image, 0.0, 0.0
        cx = int(round(self._centre[0] + (nx - 1) / 2.0 - (w - 1) / 2.0))
        cy = int(round(self._centre[1] + (ny - 1) / 2.0 - (w - 1) / 2.0))
        cx, cy = min(max(cx, 0), nx - w), min(max(cy, 0), ny - w)
        sub = image[cy : cy + w, cx : cx + w]
        return sub, cx + (w - 1) / 2.0 - (nx - 1) / 2.0, cy + (w - 1) / 2.0 - (ny - 1) / 2.0

    def _evaluate(self, mean: np.ndarray, n: int) -> TrackerEvent:
        s = self.settings
        w = self.window_px()
        sub, ox, oy = self._cut(mean, w)
        fit = fit_spot(sub, self.expected_fwhm_px, self.read_noise_e / math.sqrt(n))
        snr = float(fit.flux_snr or 0.0)
        good = fit.valid and fit.x is not None and fit.y is not None
        x: float | None = None
        y: float | None = None
        if good and fit.x is not None and fit.y is not None:
            x, y = fit.x + ox, fit.y + oy
            ref = float(np.median(self._fluxes)) if self._fluxes else None
            # below the reference flux it is not the star as acquired (a cloud): neither
            # tracked nor re-acquired until the flux returns
            if ref is not None and (fit.flux or 0.0) < s.loss_flux_fraction * ref:
                good = False
            if good and not self._lost and self._centre is not None:
                if math.hypot(x - self._centre[0], y - self._centre[1]) > w / 2.0:
                    good = False
        if good:
            assert x is not None and y is not None
            state = "reacquired" if (self._lost and self._ever) else "tracking"
            if self._lost:
                self._tracking_since = self.time_s
            self._lost, self._ever, self._bad = False, True, 0
            self._centre = (x, y)
            if len(self._fluxes) < s.reference_evaluations:
                self._fluxes.append(float(fit.flux or 0.0))
            self._adapt(snr, n)
            return TrackerEvent(self.time_s, state, x, y, w, n, snr)
        self._bad += 1
        if not self._lost and self._bad >= s.loss_evaluations:
            self._lost = True
            self._n = s.buffer_initial
            return TrackerEvent(self.time_s, "lost", None, None, w, n, snr)
        return TrackerEvent(self.time_s, "bad" if not self._lost else "lost", None, None, w, n, snr)

    def _adapt(self, snr: float, n: int) -> None:
        s = self.settings
        single = snr / math.sqrt(n) if snr > 0 else 0.0
        if single <= 0:
            self._n = s.buffer_max
            return
        want = math.ceil((s.target_snr / single) ** 2)
        self._n = int(min(max(want, s.buffer_min), s.buffer_max))
