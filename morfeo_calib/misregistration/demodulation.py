"""SPRINT on closed-loop telemetry: lock-in demodulation of sinusoidal probes.

During the observation each probe mode ``j`` is dithered on the DM at its own frequency
``f_j`` [Hz] (distinct frequencies, no one within the resolution of a harmonic of
another, all below Nyquist). :func:`demodulate` turns a record of slopes
``s[t, slope]`` [rad] and probe commands ``c[t, probe]`` [m RMS of mode] into a
measured interaction matrix ``D[slope, probe]`` [rad per m RMS of mode]:

1. both are linearly detrended (the closed loop leaves a slow, random-walk-like
   residual) and Hann-windowed; their complex amplitudes at exactly ``f_j`` are the
   windowed discrete-time Fourier sums ``X(f) = Σ_t w_t x_t e^{−2πi f t/f_s}``;
2. the complex column ``r_j = X_s(f_j) / X_{c_j}(f_j)`` (n_slopes) is the slope
   response per unit command at ``f_j`` (solved jointly, ``X_s(f_j) = Σ_k X_{c_k}(f_j)
   r_k``, which removes the window side-lobe leakage of the other probes and reduces to
   the ratio when the commands are pure sinusoids far apart). In closed loop the loop
   (rejection, latency, the command's path to the DM surface) multiplies it by one
   complex scalar ``h_j = |h_j| e^{iφ_j}``: ``r_j = h_j D_j`` with ``D_j`` real;
3. the real column is the rank-1 in-phase projection: ``φ_j = ½ arg Σ_k r_{jk}²`` is the
   phase maximising the energy of ``Re(e^{−iφ} r_j)`` and ``D̂_j = Re(e^{−iφ_j} r_j)``.

Sign and residual scale. ``φ`` is defined modulo π, i.e. ``D̂_j`` up to a sign. By
default the sign is fixed by the **in-phase command response**: ``φ_j`` is taken in
(−π/2, π/2], which assumes the transfer from the recorded command to the DM surface
has a phase within ±90° at ``f_j`` (true for a latency ``τ`` with ``f_j τ < 1/4`` and
for a loop that rejects the probe less than it passes it); with ``reference`` (e.g. the
model interaction matrix of the same probes) the sign makes each column correlate
positively with the reference column instead. Either way the returned column is
``|h_j| · D_j`` (``|h_j| = 1`` when the recorded command is the one that reaches the DM
with a pure delay): a **positive per-column scale** that the SPRINT estimator absorbs in
its per-mode optical gains.

Noise. The noise of each column is estimated from the out-of-band spectrum: the
windowed slope spectrum at the bins around ``f_j`` (``noise_bins`` on each side, outside
the main lobes of every probe and of DC), whose mean power is the variance of
``X_s(f_j)`` that is not probe signal (measurement noise plus leaked disturbance). The
per-element standard deviation of ``D̂`` is ``sqrt(P_j / 2) / |X_{c_j}(f_j)|`` (the
in-phase half of a circular complex noise; through the joint solve in general);
``noise_rms`` is its RMS over the probes [rad/m], or (``per_probe``) one value per probe.

Refusals (:class:`~morfeo_calib.misregistration.measurement.BadMeasurement`): mismatched
shapes, non-finite data, a record too short to resolve the probes (frequencies closer
than ``min_separation_bins / T``, or to DC, to Nyquist or to a harmonic of another probe;
``T`` the record length [s]), frequencies at or above Nyquist, a command without
signal at its probe frequency.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from morfeo_calib.misregistration.measurement import BadMeasurement

#: Minimum spacing of probe frequencies (and from DC, Nyquist, harmonics) in bins of 1/T.
MIN_SEPARATION_BINS = 6.0
#: Side bins (on each side of a probe, beyond the main lobes) for the noise estimate.
NOISE_BINS = 24


def _window(n: int) -> np.ndarray:
    """Periodic Hann window (main lobe ±2 bins)."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


def _detrend(x: np.ndarray) -> np.ndarray:
    """Remove the least-squares line along axis 0."""
    n = x.shape[0]
    t = np.arange(n, dtype=float) - 0.5 * (n - 1)
    mean = x.mean(axis=0)
    slope = (t @ (x - mean)) / (t @ t) if n > 1 else np.zeros_like(mean)
    return x - mean - np.outer(t, slope)


def _dtft(x: np.ndarray, freqs: np.ndarray, frame_rate: float) -> np.ndarray:
    """Windowed sums ``Σ_t x_t e^{−2πi f t/f_s}`` (x already windowed): (n_f, n_cols)."""
    t = np.arange(x.shape[0], dtype=float)
    e = np.exp(-2j * np.pi * np.outer(freqs / frame_rate, t))
    return e @ x


def check_probe_frequencies(
    n_frames: int,
    frame_rate_hz: float,
    frequencies_hz: Sequence[float] | np.ndarray,
    min_separation_bins: float = MIN_SEPARATION_BINS,
) -> np.ndarray:
    """Validate the probe frequencies against the record; return them as an array [Hz]."""
    f = np.asarray(frequencies_hz, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise BadMeasurement(f"frequencies_hz must be a non-empty 1-D list, got shape {f.shape}")
    if not np.all(np.isfinite(f)) or not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise BadMeasurement(
            f"frame rate {frame_rate_hz} Hz and probe frequencies {f.tolist()} must be finite, "
            "the frame rate positive"
        )
    nyq = 0.5 * frame_rate_hz
    if np.any(f <= 0) or np.any(f >= nyq):
        raise BadMeasurement(
            f"probe frequencies {f.tolist()} Hz must lie in (0, Nyquist = {nyq:g} Hz)"
        )
    duration = n_frames / frame_rate_hz
    df = min_separation_bins / duration  # required spacing [Hz]
    problems = []
    for j, fj in enumerate(f):
        if fj < df:
            problems.append(f"{fj:g} Hz is within {df:.3g} Hz of DC")
        if nyq - fj < df:
            problems.append(f"{fj:g} Hz is within {df:.3g} Hz of Nyquist")
        for k, fk in enumerate(f):
            if k <= j:
                continue
            if abs(fj - fk) < df:
                problems.append(f"{fj:g} and {fk:g} Hz are closer than {df:.3g} Hz")
        for k, fk in enumerate(f):
            if k == j:
                continue
            n = 2
            while n * fj < nyq + df:
                if abs(n * fj - fk) < df:
                    problems.append(f"{fk:g} Hz is within {df:.3g} Hz of harmonic {n} of {fj:g} Hz")
                n += 1
    if problems:
        spacing = _min_spacing(f, nyq)
        need = min_separation_bins / spacing if spacing > 0 else math.inf
        raise BadMeasurement(
            f"record of {n_frames} frames ({duration:.4g} s at {frame_rate_hz:g} Hz) too short "
            f"to resolve the probes (needs ≥ {min_separation_bins:g} bins of 1/T between "
            f"them, i.e. T ≥ {need:.4g} s, or other frequencies): " + "; ".join(problems)
        )
    return f


def choose_probe_frequencies(
    n_probes: int,
    n_frames: int,
    frame_rate_hz: float,
    low_hz: float,
    high_hz: float,
    step_hz: float = 1.3,
) -> np.ndarray:
    """``n_probes`` frequencies [Hz] in ``[low_hz, high_hz)`` that
    :func:`check_probe_frequencies` accepts for this record: a greedy scan by ``step_hz``
    keeping each frequency clear of the others and of their harmonics. Raises
    :class:`BadMeasurement` when the band cannot hold them."""
    out: list[float] = []
    for f in np.arange(low_hz, high_hz, step_hz):
        try:
            check_probe_frequencies(n_frames, frame_rate_hz, np.array([*out, f]))
        except BadMeasurement:
            continue
        out.append(float(f))
        if len(out) == n_probes:
            return np.array(out)
    raise BadMeasurement(
        f"only {len(out)} of {n_probes} probe frequencies fit in [{low_hz:g}, {high_hz:g}) Hz "
        f"for {n_frames} frames at {frame_rate_hz:g} Hz: use a longer record or a wider band"
    )


def _min_spacing(f: np.ndarray, nyq: float) -> float:
    gaps = [float(f.min()), float(nyq - f.max())]
    for j, fj in enumerate(f):
        for k, fk in enumerate(f):
            if k == j:
                continue
            gaps.append(abs(fj - fk))
            n = 2
            while n * fj < nyq:
                gaps.append(abs(n * fj - fk))
                n += 1
    return min(gaps)


def demodulate(
    slopes: np.ndarray,
    commands: np.ndarray,
    frame_rate_hz: float,
    frequencies_hz: Sequence[float] | np.ndarray,
    *,
    reference: np.ndarray | None = None,
    min_separation_bins: float = MIN_SEPARATION_BINS,
    noise_bins: int = NOISE_BINS,
    per_probe: bool = False,
) -> tuple[np.ndarray, float | np.ndarray]:
    """Lock-in demodulation of sinusoidal probes (module docstring).

    ``slopes`` (n_frames, n_slopes) [rad], ``commands`` (n_frames, n_probes) [m RMS of
    mode] — column ``j`` the probe command of mode ``j`` dithered at ``frequencies_hz[j]``
    — at ``frame_rate_hz``. Returns ``(matrix (n_slopes, n_probes) [rad/m], noise_rms
    [rad/m])``; each column is ``|h_j| D_j`` (a positive scale, see the module docstring),
    signed by the in-phase command response or, with ``reference`` (n_slopes, n_probes),
    by positive correlation with it. ``per_probe``: the noise as one value per probe
    column (n_probes,) [rad/m] instead of their RMS.
    """
    s = np.asarray(slopes)
    c = np.asarray(commands)
    if s.ndim != 2 or c.ndim != 2:
        raise BadMeasurement(
            f"slopes and commands must be 2-D (frames × …), got shapes {s.shape} and {c.shape}"
        )
    for name, a in (("slopes", s), ("commands", c)):
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise BadMeasurement(f"{name}: expected real numbers, got dtype {a.dtype}")
    if s.shape[0] != c.shape[0]:
        raise BadMeasurement(
            f"slopes have {s.shape[0]} frames but commands {c.shape[0]}: mismatched records"
        )
    n_frames, n_slopes = s.shape
    n_probes = c.shape[1]
    f = np.asarray(frequencies_hz, dtype=float).ravel()
    if f.size != n_probes:
        raise BadMeasurement(f"{f.size} probe frequencies for {n_probes} command columns")
    if n_frames < 4 or n_slopes == 0:
        raise BadMeasurement(f"record too short or empty: shape {s.shape}")
    for name, a in (("slopes", s), ("commands", c)):
        bad = ~np.isfinite(a)
        if bad.any():
            t, k = np.argwhere(bad)[0]
            raise BadMeasurement(
                f"{name}: {int(bad.sum())} non-finite values (first at frame {t}, column {k})"
            )
    if reference is not None:
        reference = np.asarray(reference, dtype=float)
        if reference.shape != (n_slopes, n_probes):
            raise BadMeasurement(
                f"reference shape {reference.shape}, expected {(n_slopes, n_probes)}"
            )
    f = check_probe_frequencies(n_frames, frame_rate_hz, f, min_separation_bins)

    w = _window(n_frames)
    sw = _detrend(s.astype(float)) * w[:, None]
    cw = _detrend(c.astype(float)) * w[:, None]
    xs = _dtft(sw, f, frame_rate_hz)  # (n_probes, n_slopes): X_s(f_j)
    lk = _dtft(cw, f, frame_rate_hz)  # (n_probes, n_probes): L[j, k] = X_{c_k}(f_j)
    xc = np.diag(lk)
    c_sum = np.sum(np.abs(cw), axis=0)  # bound on |X_c| of a full-amplitude sinusoid
    weak = (np.abs(xc) < 1e-3 * c_sum) | (c_sum == 0)
    if np.any(weak):
        raise BadMeasurement(
            f"probe command column(s) {np.flatnonzero(weak).tolist()} carry no signal at "
            "their probe frequency"
        )
    # r_j = X_s(f_j) / X_{c_j}(f_j), generalised to remove the (window side-lobe) leakage
    # of the other probes: X_s(f_j) = Σ_k X_{c_k}(f_j) r_k
    lk_inv = np.linalg.inv(lk)
    r_all = lk_inv @ xs

    bin_hz = frame_rate_hz / n_frames
    nyq = 0.5 * frame_rate_hz
    guard = 0.5 * min_separation_bins * bin_hz
    power = np.empty(n_probes)  # out-of-band power of X_s around each f_j
    for j in range(n_probes):
        # side bins around f_j, outside every probe's and DC's main lobe, below Nyquist
        off = np.arange(1, noise_bins + 1) * bin_hz + guard
        side = np.concatenate([f[j] - off, f[j] + off])
        keep = (side > guard) & (side < nyq - guard)
        for fk in f:
            keep &= np.abs(side - fk) >= guard
        side = side[keep]
        if side.size < 2:
            raise BadMeasurement(
                f"no out-of-band bins left near {f[j]:g} Hz to estimate the noise; "
                "lengthen the record"
            )
        power[j] = np.mean(np.abs(_dtft(sw, side, frame_rate_hz)) ** 2)
    noise_var = 0.5 * (np.abs(lk_inv) ** 2 @ power)

    matrix = np.empty((n_slopes, n_probes))
    for j in range(n_probes):
        r = r_all[j]
        phi = 0.5 * np.angle(np.sum(r * r))  # in (−π/2, π/2]: in-phase sign convention
        col = np.real(np.exp(-1j * phi) * r)
        if reference is not None and float(col @ reference[:, j]) < 0:
            col = -col
        matrix[:, j] = col
    if per_probe:
        return matrix, np.sqrt(noise_var)
    return matrix, float(math.sqrt(np.mean(noise_var)))
