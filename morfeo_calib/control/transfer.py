"""Discrete-time transfer functions of the AO temporal controllers and of the plant.

Convention
----------
A transfer function is a ratio of two polynomials **in z⁻¹**, stored as coefficient
arrays in increasing powers of z⁻¹ (the convention of ``scipy.signal.lfilter``)::

    H(z) = (b₀ + b₁ z⁻¹ + … + b_m z⁻ᵐ) / (a₀ + a₁ z⁻¹ + … + a_n z⁻ⁿ),   a₀ = 1,

i.e. the difference equation y[k] = Σ bᵢ x[k−i] − Σ_{j≥1} aⱼ y[k−j]. The denominator is
normalised so that a₀ = 1 at construction.

* The **controller** C(z) maps the measured residual e[k] (the WFS measurement, in the
  modal space) to the **command** c[k] applied to the DM (not to the command
  increment): the integrator c[k] = leak·c[k−1] + g·e[k] is C(z) = g / (1 − leak·z⁻¹).
  The measurement of frame k is used in the command of the same frame k; every
  latency (WFS integration, read-out, computation, DM response) is in the plant.
* The **plant** is a pure delay of ``d`` frames, P(z) = z⁻ᵈ: the correction seen by the
  WFS at frame k is c[k−d]. With this convention the pure integrator is stable for
  0 < g < 2·sin(π / (2(2d − 1))) (d ≥ 1 integer).
* A **fractional** total latency d = n + f (n integer, 0 < f < 1) is modelled by
  first-order (linear) interpolation, P(z) = z⁻ⁿ·((1 − f) + f·z⁻¹). This is exact for
  a WFS that integrates uniformly over the frame while the command changes a fraction
  f of the frame after the start of the exposure: the measured correction is the
  exposure-weighted mean (1 − f)·c[k−n] + f·c[k−n−1]. It keeps every transfer function
  rational, so the closed-loop poles remain the roots of a polynomial.
  **The one delay rule** (:func:`delay_taps`): the taps of z⁻ᵈ, used by the analysis
  (:func:`delay`) and, as a command delay line, by the runner
  (:class:`~morfeo_calib.control.filters.DelayLine`: the DM holds the tap-weighted
  mean of the last commands during each frame). No rounding anywhere; within
  ``DELAY_INTEGER_TOL`` of an integer the delay is that integer.
* The **multirate complementary filter** (seed App. B) around a fast controller C_f is,
  in the seed's baseband LTI approximation (every sensor measuring the same tracking
  error), C_f·(1 + g_track/(1 − z⁻¹)) (:func:`complementary_equivalent`).

Poles and zeros are reported in the z-plane (roots of z^deg·polynomial), so a pure
delay has its poles at z = 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Fractional delays closer than this to an integer are treated as that integer.
DELAY_INTEGER_TOL = 1e-9


def _poly(a: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(a, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{what}: need a non-empty 1-D coefficient array")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: coefficients must be finite")
    return arr


def polyval_zinv(coeffs: np.ndarray, z: np.ndarray | complex) -> np.ndarray:
    """Evaluate Σ cᵢ z⁻ⁱ at ``z`` (any shape; Horner's scheme in z⁻¹)."""
    zi = 1.0 / np.asarray(z, dtype=complex)
    out = np.full(zi.shape, coeffs[-1], dtype=complex)
    for c in coeffs[-2::-1]:
        out = out * zi + c
    return out


def padded_sum(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Sum of two z⁻¹ polynomials of possibly different lengths."""
    out = np.zeros(max(p.size, q.size))
    out[: p.size] += p
    out[: q.size] += q
    return out


@dataclass(frozen=True, eq=False)
class TransferFunction:
    """A rational H(z) in z⁻¹; see the module docstring for the conventions.

    ``num`` and ``den`` are coefficients in increasing powers of z⁻¹; ``den[0]`` is
    normalised to 1. ``gain`` is the scalar gain already contained in ``num``
    (C = gain·shape): it is *not* applied again, it only lets an analysis report gain
    scales as controller gains (``gain_scale × gain``). 1 when not meaningful.
    """

    num: np.ndarray
    den: np.ndarray
    gain: float = 1.0

    def __post_init__(self) -> None:
        num = _poly(self.num, "numerator")
        den = _poly(self.den, "denominator")
        if den[0] == 0.0:
            raise ValueError("den[0] must be non-zero (the filter would not be causal)")
        if not (math.isfinite(self.gain) and self.gain != 0.0):
            raise ValueError(f"gain must be finite and non-zero, got {self.gain!r}")
        object.__setattr__(self, "num", num / den[0])
        object.__setattr__(self, "den", den / den[0])
        self.num.setflags(write=False)
        self.den.setflags(write=False)

    # ----------------------------------------------------------------- evaluation
    def __call__(self, z: np.ndarray | complex) -> np.ndarray:
        """H evaluated at the complex points ``z``."""
        return polyval_zinv(self.num, z) / polyval_zinv(self.den, z)

    def frequency_response(self, freq_hz: np.ndarray, rate_hz: float) -> np.ndarray:
        """H(e^{j 2π f / fs}) at the frequencies ``freq_hz`` for sampling rate ``rate_hz``."""
        w = 2.0 * np.pi * np.asarray(freq_hz, dtype=float) / rate_hz
        return self(np.exp(1j * w))

    # ------------------------------------------------------------------ structure
    @property
    def order(self) -> int:
        """Number of state variables of a direct-form realisation."""
        return max(self.num.size, self.den.size) - 1

    def zeros(self) -> np.ndarray:
        """Finite zeros in the z-plane (a leading z⁻¹ factor is a pole at 0, not a zero)."""
        b = np.zeros(self.order + 1)
        b[: self.num.size] = self.num
        return np.roots(b).astype(complex)

    def poles(self) -> np.ndarray:
        """Poles in the z-plane (including those at z = 0 of the realisation)."""
        n = self.order
        a = np.zeros(n + 1)
        a[: self.den.size] = self.den
        return np.roots(a).astype(complex)

    def dc_gain(self) -> float:
        """H(1); ``inf`` for a controller with a pole at z = 1 (an integrator)."""
        d = float(np.sum(self.den))
        n = float(np.sum(self.num))
        if d == 0.0:
            return math.inf if n != 0.0 else math.nan
        return n / d

    # ----------------------------------------------------------------- algebra
    def scaled(self, k: float) -> TransferFunction:
        """k·H (the gain bookkeeping follows)."""
        return TransferFunction(self.num * k, self.den, self.gain * k)

    def __mul__(self, other: TransferFunction) -> TransferFunction:
        """Series connection H₁·H₂; the gain bookkeeping is the product."""
        if not isinstance(other, TransferFunction):
            return NotImplemented
        return TransferFunction(
            np.convolve(self.num, other.num),
            np.convolve(self.den, other.den),
            self.gain * other.gain,
        )

    def __repr__(self) -> str:
        return (
            f"TransferFunction(num={self.num.tolist()}, den={self.den.tolist()}, "
            f"gain={self.gain:g})"
        )


# --------------------------------------------------------------------- constructors


def integrator(gain: float, leak: float = 1.0) -> TransferFunction:
    """Leaky integrator c[k] = leak·c[k−1] + gain·e[k], C(z) = gain / (1 − leak·z⁻¹)."""
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"integrator gain must be positive and finite, got {gain!r}")
    if not (math.isfinite(leak) and 0 < leak <= 1):
        raise ValueError(f"integrator leak must be in (0, 1], got {leak!r}")
    return TransferFunction(np.array([gain]), np.array([1.0, -leak]), gain)


def iir(gain: float, zeros: Sequence[float], poles: Sequence[float]) -> TransferFunction:
    """H(z) = gain·Π(z − zᵢ)/Π(z − pᵢ) (seed Appendix A), written in z⁻¹.

    H(z) = gain·z^{−(n_p − n_z)}·Π(1 − zᵢ z⁻¹)/Π(1 − pᵢ z⁻¹): with fewer zeros than poles
    the excess appears as a pure delay; more zeros than poles is not causal.
    The seed's tip-tilt filter is ``iir(g, (0.85, 0.45), (1.0, 0.995))``.
    """
    zeros = tuple(float(z) for z in zeros)
    poles = tuple(float(p) for p in poles)
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"IIR gain must be positive and finite, got {gain!r}")
    if len(zeros) > len(poles):
        raise ValueError(
            f"{len(zeros)} zeros and {len(poles)} poles: the filter would not be causal"
        )
    num = np.concatenate([np.zeros(len(poles) - len(zeros)), np.atleast_1d(np.poly(zeros))])
    den = np.atleast_1d(np.poly(poles)).astype(float)
    return TransferFunction(gain * num.real, den.real, gain)


def delay_taps(frames: float) -> np.ndarray:
    """Coefficients of z⁻ʲ, j = 0, 1, …, of the plant z⁻ᵈ (module docstring): 1 at ``d``
    for an integer ``d``; (1 − f) at n and f at n + 1 for ``d = n + f``."""
    if not (math.isfinite(frames) and frames >= 0):
        raise ValueError(f"delay must be finite and ≥ 0 frames, got {frames!r}")
    n = math.floor(frames)
    f = frames - n
    if f < DELAY_INTEGER_TOL:
        return np.concatenate([np.zeros(n), [1.0]])
    if f > 1 - DELAY_INTEGER_TOL:
        return np.concatenate([np.zeros(n + 1), [1.0]])
    return np.concatenate([np.zeros(n), [1.0 - f, f]])


def delay(frames: float) -> TransferFunction:
    """The plant P(z) = z⁻ᵈ; fractional d by linear interpolation (:func:`delay_taps`)."""
    return TransferFunction(delay_taps(frames), np.array([1.0]))


def complementary_equivalent(fast: TransferFunction, tracking_gain: float) -> TransferFunction:
    """C_f·(1 + g/(1 − z⁻¹)) = C_f·((1 + g) − z⁻¹)/(1 − z⁻¹): the multirate complementary
    filter's LTI equivalent (seed App. B, module docstring); ``fast.gain`` is kept."""
    g = float(tracking_gain)
    if not (math.isfinite(g) and g > 0):
        raise ValueError(f"tracking gain must be positive, got {tracking_gain!r}")
    return TransferFunction(
        np.convolve(fast.num, [1.0 + g, -1.0]), np.convolve(fast.den, [1.0, -1.0]), fast.gain
    )
