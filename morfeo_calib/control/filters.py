"""Time-domain temporal filters: a vectorised stepper, the closing gain ramp, POLC leakage.

* :class:`DiscreteFilter` runs a :class:`~morfeo_calib.control.transfer.TransferFunction`
  (or per-mode coefficients) on many modes at once, one frame per :meth:`~DiscreteFilter.step`,
  in transposed direct form II — the realisation of ``scipy.signal.lfilter``, whose
  output it reproduces.
* :class:`DelayLine` is the plant z⁻ᵈ of the analysis as the runner applies it (the one
  delay rule, :func:`~morfeo_calib.control.transfer.delay_taps`).
* :func:`gain_ramp` is the progressive loop closure of the seed (Sec. "Gain Scheduling").
* :func:`wiener_steady_state_gain`, :func:`polc_steady_state_gain` and
  :func:`polc_update` are the pseudo-open-loop relations of seed Appendix C.

Matrix shapes follow the project conventions: interaction ``D[slope, mode]``,
reconstructor ``R[mode, slope]``, projection ``P[dm_command, layer_mode]``.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.control.transfer import TransferFunction, delay_taps


class DiscreteFilter:
    """A causal IIR filter Σbᵢz⁻ⁱ / Σaⱼz⁻ʲ stepped frame by frame on ``n_modes`` channels.

    The one difference-equation controller of the package: the runner's HO, LO and Ref
    controllers (:class:`~morfeo_calib.runner.masked_controller.MaskedController`, also
    exported as :class:`~morfeo_calib.runner.loop.LinearController`), the multirate
    fusion and the closed-loop simulation all step it.

    ``num`` and ``den`` are either 1-D (shared by every mode) or 2-D of shape
    ``(n_coefficients, n_modes)`` (one filter per mode, e.g. modal gains); ``den[0]`` must
    be non-zero and is normalised to 1. The state is that of the transposed direct form
    II: ``state[i]`` is the part of the next outputs already determined by past inputs
    and outputs, so :meth:`free_response` (= ``state[0]``) is the output the filter would
    give for a zero input at this frame — what a loop with an algebraic path needs.

    ``gain_ramp`` (optional): the input of channel ``i`` at its ``n``-th update is
    multiplied by ``gain_ramp[min(n, len − 1)]`` (a progressive loop closure,
    :func:`gain_ramp`; the input-side gain keeps the command built so far when the gain
    changes). :meth:`step` with a ``mask`` updates only those channels — the others keep
    their state, their output and their ramp position (a mode the current sensor pattern
    does not observe is *held*, not fed a zero); :meth:`hold` skips a frame for every
    channel while the ramp advances (no measurement at all).
    """

    def __init__(
        self,
        num: np.ndarray | TransferFunction,
        den: np.ndarray | None = None,
        n_modes: int | None = None,
        gain_ramp: np.ndarray | None = None,
    ) -> None:
        if isinstance(num, TransferFunction):
            if den is not None:
                raise ValueError("give a TransferFunction or (num, den), not both")
            den = num.den
            num = num.num
        if den is None:
            raise ValueError("a denominator is needed")
        b = np.asarray(num, dtype=float)
        a = np.asarray(den, dtype=float)
        if b.ndim not in (1, 2) or a.ndim not in (1, 2) or b.size == 0 or a.size == 0:
            raise ValueError("num and den must be non-empty 1-D or 2-D coefficient arrays")
        widths = {x.shape[1] for x in (b, a) if x.ndim == 2}
        if n_modes is not None:
            widths.add(n_modes)
        if len(widths) > 1:
            raise ValueError(f"num {b.shape}, den {a.shape} and n_modes={n_modes} disagree")
        n_modes = widths.pop() if widths else 1
        if n_modes < 1:
            raise ValueError("n_modes must be at least 1")
        if b.ndim == 1:
            b = np.repeat(b[:, None], n_modes, axis=1)
        if a.ndim == 1:
            a = np.repeat(a[:, None], n_modes, axis=1)
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
            raise ValueError("coefficients must be finite")
        if np.any(a[0] == 0):
            raise ValueError("den[0] must be non-zero")
        n = max(b.shape[0], a.shape[0])
        bb = np.zeros((n, n_modes))
        aa = np.zeros((n, n_modes))
        bb[: b.shape[0]] = b / a[0]
        aa[: a.shape[0]] = a / a[0]
        self.b = bb
        self.a = aa
        self.n_modes = n_modes
        self.state = np.zeros((n - 1, n_modes))
        ramp = None if gain_ramp is None else np.asarray(gain_ramp, dtype=float).ravel()
        self.ramp = None if ramp is None or ramp.size == 0 else ramp
        self.frames = np.zeros(n_modes, dtype=int)  # updates per channel (ramp position)
        self._out = np.zeros(n_modes)

    @property
    def direct_gain(self) -> np.ndarray:
        """b₀ per mode: the part of the output proportional to the current input."""
        return self.b[0]

    @property
    def command(self) -> np.ndarray:
        """The latest output of every channel (held channels keep theirs)."""
        return self._out

    def reset(self) -> None:
        """Zero the state (filter at rest), the outputs and the ramp positions."""
        self.state[:] = 0.0
        self.frames[:] = 0
        self._out = np.zeros(self.n_modes)

    def free_response(self) -> np.ndarray:
        """The output this frame would have for a zero input (does not advance)."""
        if self.state.shape[0] == 0:
            return np.zeros(self.n_modes)
        return self.state[0].copy()

    def _advance(self, x: np.ndarray, cols) -> np.ndarray:
        b, a = self.b[:, cols], self.a[:, cols]
        z = self.state[:, cols]
        if z.shape[0] == 0:
            return b[0] * x
        y = b[0] * x + z[0]
        new = np.empty_like(z)
        if z.shape[0] > 1:
            new[:-1] = b[1:-1] * x + z[1:] - a[1:-1] * y
        new[-1] = b[-1] * x - a[-1] * y
        self.state[:, cols] = new
        return y

    def step(self, x: np.ndarray | float, mask: np.ndarray | None = None) -> np.ndarray:
        """Advance one frame with input ``x`` (shape ``(n_modes,)`` or scalar) on the
        channels of ``mask`` (all when ``None``); return every channel's output."""
        u = np.broadcast_to(np.asarray(x, dtype=float), (self.n_modes,))
        if self.ramp is not None:
            u = u * self.ramp[np.minimum(self.frames, self.ramp.size - 1)]
        if mask is None:
            y = self._advance(u, slice(None))
            self.frames += 1
            self._out = y
            return y
        m = np.asarray(mask, dtype=bool)
        if not m.any():
            return self._out
        out = self._out.copy()
        out[m] = self._advance(u[m], m)
        self.frames[m] += 1
        self._out = out
        return out

    def hold(self) -> np.ndarray:
        """Skip this frame on every channel (no measurement): state and outputs kept, the
        gain ramp advances; returns the outputs."""
        self.frames += 1
        return self._out

    def run(self, x: np.ndarray) -> np.ndarray:
        """Filter a sequence ``x[frame, mode]`` (or ``x[frame]``), continuing from the state."""
        x = np.asarray(x, dtype=float)
        squeeze = x.ndim == 1
        x2 = x[:, None] if squeeze else x
        y = np.empty((x2.shape[0], self.n_modes))
        for k in range(x2.shape[0]):
            y[k] = self.step(x2[k])
        return y[:, 0] if squeeze else y


class DelayLine:
    """The command latency z⁻ᵈ of a loop, in frames of that loop (d ≥ 1, fractional
    allowed: the one rule of :func:`~morfeo_calib.control.transfer.delay_taps`).

    :meth:`push` takes the command c[k] computed at the end of frame k and returns what
    acts during frame k + 1: Σ_{j ≥ 1} t_j·c[k + 1 − j] with t_j the taps of z⁻ᵈ — for an
    integer d the command of d − 1 frames before, for d = n + f the mean
    (1 − f)·c[k + 1 − n] + f·c[k − n] that a WFS integrating over frame k + 1 sees when
    the DM moves a fraction f into the frame. The measurement of frame k + 1 therefore
    sees exactly P(z) = z⁻ᵈ applied to the commands, as the analysis assumes.
    """

    def __init__(self, delay_frames: float, shape) -> None:
        taps = delay_taps(float(delay_frames))
        if taps[0] != 0.0:
            raise ValueError(
                f"a delay of {delay_frames!r} frames is below one frame: a frame's command "
                "acts from the next frame on (d ≥ 1)"
            )
        self.delay_frames = float(delay_frames)
        self.taps = taps[1:]  # t_1, t_2, ...
        self._hist = [np.zeros(shape) for _ in range(self.taps.size)]  # c[k], c[k−1], …
        self.output = np.zeros(shape)

    def push(self, command: np.ndarray) -> np.ndarray:
        """Add c[k]; return (and keep in :attr:`output`) what acts during frame k + 1."""
        self._hist = [np.array(command, dtype=float), *self._hist[:-1]]
        out = self.taps[0] * self._hist[0]
        for t, c in zip(self.taps[1:], self._hist[1:], strict=True):
            if t != 0.0:
                out = out + t * c
        self.output = out
        return out


def gain_ramp(
    final_gain: float,
    n_ramp_frames: int,
    n_frames: int,
    start_gain: float = 0.0,
) -> np.ndarray:
    """The gain of each frame of a progressive loop closure.

    Linear from ``start_gain`` at frame 0 to ``final_gain`` at frame ``n_ramp_frames``,
    constant afterwards: g[k] = g₀ + (g − g₀)·min(k, N)/N; ``n_ramp_frames = 0`` is an
    abrupt closure (g[k] = g for every k). In a loop the ramped gain multiplies the
    controller *input* (c = F(z){g[k]·e[k]}, F the unit-gain filter shape), which for
    the integrator is the usual c[k] = c[k−1] + g[k]·e[k]: the command built up so far
    is kept when the gain changes (no bump).
    """
    if n_frames < 0 or n_ramp_frames < 0:
        raise ValueError("frame counts must be non-negative")
    if not (math.isfinite(final_gain) and math.isfinite(start_gain)):
        raise ValueError("gains must be finite")
    k = np.arange(n_frames, dtype=float)
    if n_ramp_frames == 0:
        return np.full(n_frames, float(final_gain))
    frac = np.minimum(k, n_ramp_frames) / n_ramp_frames
    return start_gain + (final_gain - start_gain) * frac


# ------------------------------------------------------------------ POLC (Appendix C)


def wiener_steady_state_gain(turbulence_var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """Per-mode DC gain of the POLC loop, G = σ²_turb / (σ²_turb + σ²_noise) (seed App. C).

    The gain from the disturbance to the steady-state correction of one mode when the
    modes are decoupled (diagonal D, C_Φ and C_n): the POLC loop behaves as a leaky
    integrator that relaxes the correction of noise-dominated modes. Exact in that
    diagonal case (see :func:`polc_steady_state_correction`), an approximation otherwise.
    """
    t = np.asarray(turbulence_var, dtype=float)
    n = np.asarray(noise_var, dtype=float)
    if np.any(t < 0) or np.any(n < 0):
        raise ValueError("variances must be non-negative")
    tot = t + n
    if np.any(tot == 0):
        raise ValueError("σ²_turb + σ²_noise must be positive for every mode")
    return t / tot


def _check_polc(p: np.ndarray, r: np.ndarray, d_dm: np.ndarray) -> None:
    if p.ndim != 2 or r.ndim != 2 or d_dm.ndim != 2:
        raise ValueError("P, R and D_DM must be matrices")
    if p.shape[1] != r.shape[0]:
        raise ValueError(f"P {p.shape} and R {r.shape}: P's columns must be R's modes")
    if d_dm.shape != (r.shape[1], p.shape[0]):
        raise ValueError(
            f"D_DM must be [slope, dm_command] = {(r.shape[1], p.shape[0])}, got {d_dm.shape}"
        )


def polc_steady_state_gain(p: np.ndarray, r: np.ndarray, d_dm: np.ndarray) -> np.ndarray:
    """T_ss = (I − P R D_DM)⁻¹ P R, the DC gain from measured slopes to commands.

    Seed Appendix C, Eq. (T_ss), for any temporal filter with an integrator. Shapes:
    ``P[dm_command, mode]``, ``R[mode, slope]``, ``D_DM[slope, dm_command]``; the result is
    ``T[dm_command, slope]``. With a perfect model (D_DM = D, P = I) and the MMSE
    reconstructor it equals C_Φ Dᵀ C_n⁻¹. Raises ``ValueError`` when H = I − P R D_DM is
    singular (R D_DM = I on some mode: no leakage, the DC gain is infinite).
    """
    p = np.asarray(p, dtype=float)
    r = np.asarray(r, dtype=float)
    d_dm = np.asarray(d_dm, dtype=float)
    _check_polc(p, r, d_dm)
    pr = p @ r
    h = np.eye(p.shape[0]) - pr @ d_dm
    if np.linalg.cond(h) > 1.0 / np.finfo(float).eps:
        raise ValueError("H = I − P R D_DM is singular: some mode has no leakage (infinite gain)")
    return np.linalg.solve(h, pr)


def polc_steady_state_correction(
    p: np.ndarray, r: np.ndarray, d_dm: np.ndarray, d_true: np.ndarray | None = None
) -> np.ndarray:
    """DC gain G from the disturbance (modes) to the steady-state commands.

    Closing c = T_ss·s on s = D_true·φ − D_DM·c + n gives c = (I + T_ss D_DM)⁻¹ T_ss
    (D_true φ + n), and since (I + T_ss D_DM)⁻¹ T_ss = P R exactly, G = P R D_true
    (``d_true`` defaults to ``d_dm`` when the modes of φ are the DM's): the steady
    state is the open-loop (POL) estimate, whatever the loop gain. It is computed here
    through T_ss, so it also checks that identity. With diagonal, decoupled modes it
    reduces to :func:`wiener_steady_state_gain`.
    """
    d_dm = np.asarray(d_dm, dtype=float)
    d_true = d_dm if d_true is None else np.asarray(d_true, dtype=float)
    t = polc_steady_state_gain(p, r, d_dm)
    m = np.eye(t.shape[0]) + t @ d_dm
    return np.linalg.solve(m, t @ d_true)


def polc_update(
    c_prev: np.ndarray,
    s_meas: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    d_dm: np.ndarray,
    gain: float,
) -> np.ndarray:
    """One frame of POLC with an integrator Γ = g/(1 − z⁻¹) (seed App. C, Eq. controller).

    c[k] = c[k−1] + g·(P R (s_meas[k] + D_DM c[k−1]) − c[k−1]): the pseudo-open-loop
    slopes s_meas + D_DM c[k−1] are reconstructed and the command moves a fraction g
    towards that estimate — c = (I + Γ H z⁻¹)⁻¹ Γ P R s_meas with H = I − P R D_DM.
    """
    c_prev = np.asarray(c_prev, dtype=float)
    s_pol = np.asarray(s_meas, dtype=float) + d_dm @ c_prev
    return c_prev + gain * (p @ (r @ s_pol) - c_prev)
