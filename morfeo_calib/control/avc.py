"""Adaptive vibration cancellation (AVC): narrow-band resonators beside the loop filter.

Seed Sec. "Adaptive Vibration Cancellation" (ESO heritage: Muradore et al. 2012): in
parallel to the temporal filter of a mode, each AVC *instance* rejects one narrow line.

The instance (lock-in form)
---------------------------
An instance on a mode demodulates the mode's residual ``e[k]`` at its phase ``θ[k]``
(advanced by ``Ω = 2π f / f_s`` each frame), integrates the two quadratures and
re-modulates them with a phase lead ``φ``::

    a[k] = a[k−1] + g·e[k]·cos θ[k],   b[k] = b[k−1] + g·e[k]·sin θ[k]
    u[k] = a[k]·cos(θ[k] + φ) + b[k]·sin(θ[k] + φ)

``u`` adds to the mode's command (same sign convention as the controller:
:mod:`morfeo_calib.control.transfer`, residual → command, plant ``z^−d``). With the
frequency held, its impulse response is ``g·cos(Ωn + φ)``: the instance **is** the
resonator

    C_i(z) = g·(cos φ − cos(φ − Ω)·z⁻¹) / (1 − 2 cos Ω·z⁻¹ + z⁻²),

with a pole pair on the unit circle at ``e^{±jΩ}`` (infinite gain at the line), and is
analysed as one (:func:`instance_transfer`, :func:`with_instances`).

Design
------
With the loop filter ``C`` closed on the plant ``P = z^−d``, an instance sees the plant
``T = P·S₀``, ``S₀ = 1/(1 + C·P)`` (the loop's own model: its delay and controller). The
phase lead compensates it at the line, ``φ = −arg T(e^{jΩ})``, and the gain is
``g = γ / |T(e^{jΩ})|``. Near the line the loop's extra rejection is then

    S/S₀ = 1/(1 + T·C_i) ≈ jδ / (jδ + γ/2),   δ = Ω' − Ω [rad/frame],

a notch whose −3 dB full width is ``γ f_s / (2π)`` Hz: ``γ = 2π·width_hz / f_s``
(:data:`DEFAULT_NOTCH_WIDTH_HZ` gives ≤ −20 dB within ±0.05 Hz of the line). A phase
error ε of ``φ`` rotates the loop gain by ε: stable for |ε| < 90° at small γ.

Frequency tracking (PLL)
------------------------
A line at ``ω`` away from ``Ω`` makes the phasor ``a + jb`` turn at ``Ω − ω`` per frame.
The tracker moves ``Ω`` by ``−k·(a·Δb − b·Δa)``, that rotation weighted by the phasor's
squared amplitude; the product stores ``k = k₀ / A²`` with ``A`` the line's amplitude
(:data:`DEFAULT_PLL_GAIN` = ``k₀``), so the tracking dynamics do not depend on the
line's strength, and an instance that has not locked yet (``a, b ≈ 0``) does not move
its frequency. ``Ω`` stays within ``max_drift_hz`` of the design frequency.

Detection
---------
:func:`detect_lines`: Welch PSD of a mode's telemetry (pseudo-open-loop or residual),
continuum as the running median over ±``half_window`` bins (exact for a locally
monotonic continuum, robust to the lines), and a line where the PSD over the continuum
exceeds the χ² quantile of the Welch estimate (its equivalent degrees of freedom, Welch
1967) at a family-wise false-alarm probability ``false_alarm`` over all bins tested. The
line's frequency is refined on the zero-padded periodogram of the whole record, its
amplitude from the excess power (``A = √(2·excess)``), its width as the excess's
equivalent bandwidth.

Units: frequencies [Hz], ``Ω`` [rad/frame], amplitudes in the mode's unit (rad for
tip-tilt, m for a modal coefficient); gains dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from morfeo_calib.control.analysis import is_stable, sensitivity_peak
from morfeo_calib.control.transfer import TransferFunction, delay, padded_sum, polyval_zinv

#: −3 dB full width of a default notch [Hz]: ≤ −20 dB within ±0.05 Hz of its line.
DEFAULT_NOTCH_WIDTH_HZ = 1.2
#: ``k₀`` of the frequency tracker (rotation per frame → ΔΩ [rad/frame]).
DEFAULT_PLL_GAIN = 0.02
#: How far the tracker may move an instance from its design frequency [Hz].
DEFAULT_MAX_DRIFT_HZ = 2.0


@dataclass(frozen=True)
class AVCInstance:
    """One instance: the mode it acts on, its line and its design (module docstring).

    ``gain`` is ``g`` of the resonator, ``rejection_gain`` the normalised ``γ``;
    ``plant_phase_rad`` / ``plant_gain`` are ``arg T`` and ``|T|`` at the line, from the
    loop's own model; ``phase_rad`` = ``−plant_phase_rad`` unless a phase error is
    applied on purpose. ``pll_gain`` = ``k₀ / amplitude²``.
    """

    mode: str
    frequency_hz: float
    rate_hz: float
    gain: float
    phase_rad: float
    rejection_gain: float
    plant_phase_rad: float
    plant_gain: float
    amplitude: float
    pll_gain: float
    max_drift_hz: float = DEFAULT_MAX_DRIFT_HZ

    @property
    def omega(self) -> float:
        """Ω [rad/frame]."""
        return 2.0 * math.pi * self.frequency_hz / self.rate_hz

    @property
    def notch_width_hz(self) -> float:
        """Design −3 dB full width of the notch [Hz]: ``γ f_s / 2π``."""
        return self.rejection_gain * self.rate_hz / (2.0 * math.pi)

    def to_json(self) -> dict:
        return asdict(self)


def instance_transfer(inst: AVCInstance) -> TransferFunction:
    """The resonator ``C_i(z)`` of an instance with its frequency held."""
    w, phi, g = inst.omega, inst.phase_rad, inst.gain
    return TransferFunction(
        np.array([g * math.cos(phi), -g * math.cos(phi - w)]),
        np.array([1.0, -2.0 * math.cos(w), 1.0]),
    )


def parallel(a: TransferFunction, b: TransferFunction) -> TransferFunction:
    """``a + b`` (two controllers acting on the same residual; ``a``'s gain kept)."""
    num = padded_sum(np.convolve(a.num, b.den), np.convolve(b.num, a.den))
    return TransferFunction(num, np.convolve(a.den, b.den), a.gain)


def with_instances(controller: TransferFunction, instances: Sequence[AVCInstance]):
    """The mode's controller with its AVC instances in parallel."""
    total = controller
    for inst in instances:
        total = parallel(total, instance_transfer(inst))
    return total


def seen_plant(controller: TransferFunction, delay_frames: float, freq_hz, rate_hz: float):
    """``T = P·S₀`` at ``freq_hz`` [complex]: the plant an instance sees through the
    loop closed by ``controller`` on ``P = z^−d``."""
    z = np.exp(2j * math.pi * np.asarray(freq_hz, float) / rate_hz)
    p = delay(delay_frames)
    pz = polyval_zinv(p.num, z) / polyval_zinv(p.den, z)
    cz = controller(z)
    return pz / (1.0 + cz * pz)


def design_instance(
    mode: str,
    frequency_hz: float,
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    *,
    amplitude: float = 1.0,
    width_hz: float = DEFAULT_NOTCH_WIDTH_HZ,
    pll_gain0: float = DEFAULT_PLL_GAIN,
    max_drift_hz: float = DEFAULT_MAX_DRIFT_HZ,
    phase_error_rad: float = 0.0,
) -> AVCInstance:
    """An instance for the line at ``frequency_hz`` on a mode whose loop filter
    ``controller`` runs at ``rate_hz`` with the plant delay ``delay_frames``
    (module docstring); ``phase_error_rad`` offsets ``φ`` (robustness studies)."""
    if not (0.0 < frequency_hz < rate_hz / 2.0):
        raise ValueError(
            f"an AVC line must lie in (0, {rate_hz / 2:g}) Hz (the Nyquist band), "
            f"got {frequency_hz:g} Hz"
        )
    if not (width_hz > 0.0 and math.isfinite(width_hz)):
        raise ValueError(f"notch width must be a positive number of Hz, got {width_hz!r}")
    if not (amplitude > 0.0 and math.isfinite(amplitude)):
        raise ValueError(f"line amplitude must be positive and finite, got {amplitude!r}")
    t = complex(seen_plant(controller, delay_frames, frequency_hz, rate_hz))
    gamma = 2.0 * math.pi * width_hz / rate_hz
    return AVCInstance(
        mode=mode,
        frequency_hz=float(frequency_hz),
        rate_hz=float(rate_hz),
        gain=gamma / abs(t),
        phase_rad=-math.atan2(t.imag, t.real) + phase_error_rad,
        rejection_gain=gamma,
        plant_phase_rad=math.atan2(t.imag, t.real),
        plant_gain=abs(t),
        amplitude=float(amplitude),
        pll_gain=pll_gain0 / amplitude**2,
        max_drift_hz=float(max_drift_hz),
    )


# ------------------------------------------------------------------ loop analysis


@dataclass(frozen=True)
class AVCLoopVerdict:
    """The loop of one mode with its instances: ‖S‖∞ (``inf`` if unstable), stability,
    and the instances responsible when it fails (empty when it passes)."""

    mode: str
    sensitivity_peak: float
    stable: bool
    passed: bool
    offending: tuple[str, ...]

    def describe(self) -> str:
        if self.passed:
            return f"{self.mode}: ‖S‖∞ {self.sensitivity_peak:.3g} with its AVC instances"
        what = "unstable" if not self.stable else f"‖S‖∞ {self.sensitivity_peak:.3g}"
        return f"{self.mode}: {what} with AVC instances " + ", ".join(self.offending)


def _label(inst: AVCInstance) -> str:
    return f"{inst.mode}@{inst.frequency_hz:.3f}Hz"


def avc_loop_check(
    mode: str,
    controller: TransferFunction,
    delay_frames: float,
    instances: Sequence[AVCInstance],
    max_sensitivity_peak: float,
) -> AVCLoopVerdict:
    """Judge the loop of ``mode`` with every instance acting on it: it passes when it is
    stable and ‖S‖∞ < ``max_sensitivity_peak``. When it fails, the offending instances
    are those whose removal alone lowers the peak the most (all of them when removing
    any single one does not help — the fix is then a lower gain for all)."""
    insts = [i for i in instances if i.mode == mode]
    total = with_instances(controller, insts)
    peak = sensitivity_peak(total, delay_frames)
    stable = is_stable(total, delay_frames)
    passed = stable and peak < max_sensitivity_peak
    offending: tuple[str, ...] = ()
    if not passed:
        without = []
        for k, inst in enumerate(insts):
            rest = insts[:k] + insts[k + 1 :]
            without.append((sensitivity_peak(with_instances(controller, rest), delay_frames), inst))
        fixing = [inst for p, inst in without if p < max_sensitivity_peak]
        if fixing:
            offending = tuple(_label(i) for i in fixing)
        elif without and min(p for p, _ in without) < peak:
            best = min(p for p, _ in without)
            offending = tuple(_label(i) for p, i in without if p <= best * (1 + 1e-9))
        else:
            offending = tuple(_label(i) for i in insts)
    return AVCLoopVerdict(mode, float(peak), bool(stable), bool(passed), offending)


def rejection_ratio(inst: AVCInstance, controller, delay_frames: float, freq_hz) -> np.ndarray:
    """``|S/S₀|`` at ``freq_hz``: the extra rejection the instance adds to the loop."""
    z = np.exp(2j * math.pi * np.asarray(freq_hz, float) / inst.rate_hz)
    t = seen_plant(controller, delay_frames, freq_hz, inst.rate_hz)
    return np.abs(1.0 / (1.0 + t * instance_transfer(inst)(z)))


# ------------------------------------------------------------ time-domain instance


class AVCBank:
    """The instances of a set of modes running frame by frame (module docstring):
    :meth:`step` takes the residual of every mode and returns the AVC commands to add.
    ``track=False`` holds every frequency (the resonators of the analysis)."""

    def __init__(self, instances: Sequence[AVCInstance], modes: Sequence[str], track=True):
        index = {m: i for i, m in enumerate(modes)}
        unknown = sorted({i.mode for i in instances} - set(index))
        if unknown:
            raise ValueError(f"AVC instances on unknown modes {unknown}; modes are {list(modes)}")
        self.instances = list(instances)
        self.n_modes = len(modes)
        self.track = bool(track)
        self.mode_index = np.array([index[i.mode] for i in instances], dtype=int)
        self.gain = np.array([i.gain for i in instances], float)
        self.phase = np.array([i.phase_rad for i in instances], float)
        self.pll = np.array([i.pll_gain for i in instances], float)
        self.omega0 = np.array([i.omega for i in instances], float)
        self.max_dw = np.array([2 * math.pi * i.max_drift_hz / i.rate_hz for i in instances])
        self.omega = self.omega0.copy()
        self.theta = np.zeros(len(instances))
        self.a = np.zeros(len(instances))
        self.b = np.zeros(len(instances))

    @property
    def frequencies_hz(self) -> np.ndarray:
        rates = np.array([i.rate_hz for i in self.instances], float)
        return self.omega * rates / (2.0 * math.pi)

    def step(self, residual: np.ndarray) -> np.ndarray:
        """One frame: ``residual`` [n_modes] → the commands to add [n_modes]."""
        e = np.asarray(residual, float)[self.mode_index]
        c, s = np.cos(self.theta), np.sin(self.theta)
        da, db = self.gain * e * c, self.gain * e * s
        a_old, b_old = self.a, self.b
        self.a, self.b = a_old + da, b_old + db
        out = np.zeros(self.n_modes)
        u = self.a * np.cos(self.theta + self.phase) + self.b * np.sin(self.theta + self.phase)
        np.add.at(out, self.mode_index, u)
        if self.track:
            # the phasor a + jb turns at Ω − ω_line: |A|²·(its rotation this frame)
            err = a_old * self.b - b_old * self.a
            w = self.omega - self.pll * err
            self.omega = np.clip(w, self.omega0 - self.max_dw, self.omega0 + self.max_dw)
        self.theta = np.mod(self.theta + self.omega, 2.0 * math.pi)
        return out


# -------------------------------------------------------------------- detection


@dataclass(frozen=True)
class Line:
    """A detected line: frequency [Hz], amplitude (mode's unit, sinusoid peak), width
    [Hz] (equivalent bandwidth of the excess), peak PSD over continuum, and the detection
    threshold of that ratio."""

    frequency_hz: float
    amplitude: float
    width_hz: float
    ratio: float
    threshold: float


def welch_dof(nperseg: int, n_segments: int, step: int) -> float:
    """Equivalent χ² degrees of freedom of a Hann-window Welch estimate (Welch 1967)."""
    w = np.hanning(nperseg + 2)[1:-1]  # scipy's periodic-safe Hann
    norm = float(np.sum(w**2)) ** 2
    k = n_segments
    acc = 0.0
    for lag in range(1, k):
        shift = lag * step
        if shift >= nperseg:
            break
        rho2 = float(np.sum(w[: nperseg - shift] * w[shift:])) ** 2 / norm
        acc += (k - lag) * rho2
    return 2.0 * k * k / (k + 2.0 * acc)


def detect_lines(
    x: np.ndarray,
    rate_hz: float,
    *,
    nperseg: int = 1024,
    half_window: int = 12,
    false_alarm: float = 1e-3,
    f_min_hz: float = 0.5,
) -> list[Line]:
    """Narrow lines of the series ``x`` sampled at ``rate_hz`` (module docstring)."""
    import scipy.signal as ss
    from scipy.stats import chi2

    x = np.asarray(x, float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ValueError("telemetry for line detection must be a finite 1-D series")
    nperseg = int(min(nperseg, x.size // 8))
    if nperseg < 64:
        raise ValueError(f"telemetry too short for line detection: {x.size} samples")
    step = nperseg // 2
    f, p = ss.welch(x - x.mean(), fs=rate_hz, window="hann", nperseg=nperseg, noverlap=step)
    n_seg = 1 + (x.size - nperseg) // step
    nu = welch_dof(nperseg, n_seg, step)
    # running median of the PSD, corrected to the continuum's mean (median of χ²_ν/ν)
    pad = np.pad(p, half_window, mode="reflect")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * half_window + 1)
    cont = np.median(windows, axis=1) / (chi2.median(nu) / nu)
    usable = (f >= max(f_min_hz, (half_window + 1) * f[1])) & (f < rate_hz / 2 - half_window * f[1])
    n_tests = int(usable.sum())
    if n_tests == 0:
        return []
    thr = float(chi2.isf(false_alarm / n_tests, nu) / nu)
    ratio = p / cont
    cand = np.flatnonzero(usable & (ratio > thr))
    lines: list[Line] = []
    df = f[1] - f[0]
    taken = np.zeros(f.size, bool)
    for i in sorted(cand, key=lambda i: -ratio[i]):
        if taken[max(i - 2, 0) : i + 3].any():
            continue
        lo, hi = max(i - 2, 0), min(i + 3, f.size)
        excess = float(np.sum(np.maximum(p[lo:hi] - cont[lo:hi], 0.0)) * df)
        if excess <= 0.0:
            continue
        taken[lo:hi] = True
        peak_excess = float(p[i] - cont[i])
        lines.append(
            Line(
                frequency_hz=_refine_frequency(x, rate_hz, float(f[i]), df),
                amplitude=math.sqrt(2.0 * excess),
                width_hz=excess / peak_excess if peak_excess > 0 else float(df),
                ratio=float(ratio[i]),
                threshold=thr,
            )
        )
    return sorted(lines, key=lambda ln: ln.frequency_hz)


def _refine_frequency(x: np.ndarray, rate_hz: float, f0: float, df: float) -> float:
    """The periodogram peak of the whole record (Hann, zero-padded ×8) within ±1.5 Welch
    bins of ``f0``."""
    n = x.size
    nfft = 1 << int(math.ceil(math.log2(8 * n)))
    spec = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(n), nfft)) ** 2
    freqs = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    sel = np.flatnonzero(np.abs(freqs - f0) <= 1.5 * df)
    if sel.size == 0:
        return f0
    return float(freqs[sel[np.argmax(spec[sel])]])


def design_from_lines(
    mode: str,
    lines: Sequence[Line],
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    max_instances: int | None = None,
    **kwargs,
) -> list[AVCInstance]:
    """One instance per detected line, strongest first (at most ``max_instances``)."""
    chosen = sorted(lines, key=lambda ln: -ln.amplitude)[: max_instances or None]
    return [
        design_instance(
            mode,
            ln.frequency_hz,
            controller,
            delay_frames,
            rate_hz,
            amplitude=ln.amplitude,
            **kwargs,
        )  # fmt: skip
        for ln in sorted(chosen, key=lambda ln: ln.frequency_hz)
    ]


def scaled_gains(instances: Sequence[AVCInstance], factor: float) -> list[AVCInstance]:
    """The instances with ``g`` and ``γ`` scaled by ``factor`` (a wider, more aggressive
    notch for ``factor`` > 1)."""
    return [replace(i, gain=i.gain * factor, rejection_gain=i.rejection_gain * factor)
            for i in instances]  # fmt: skip
