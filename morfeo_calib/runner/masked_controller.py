"""A multichannel difference equation whose channels can be held individually.

Same law and conventions as :class:`~morfeo_calib.runner.loop.LinearController`
(``c_k = Σ b_i u_{k−i} − Σ_{j≥1} a_j c_{k−j}``, ``u_k = g_k e_k`` with the product's gain
ramp ``g``, num/den in increasing powers of z⁻¹), but :meth:`MaskedController.step`
updates only the channels of ``mask``: the others keep their whole state and command (a
mode the current sensor-validity pattern does not observe is *held*, not fed a zero —
for an IIR the two differ). The gain ramp advances with each channel's own updates.
"""

from __future__ import annotations

import numpy as np


class MaskedController:
    """``n_channels`` copies of one num/den filter, each stepped only when measured."""

    def __init__(self, num: np.ndarray, den: np.ndarray, n_channels: int, gain_ramp=None) -> None:
        num = np.atleast_1d(np.asarray(num, dtype=float))
        den = np.atleast_1d(np.asarray(den, dtype=float))
        if num.ndim != 1 or den.ndim != 1 or num.size == 0 or den.size == 0 or den[0] == 0:
            raise ValueError("num and den must be non-empty 1-D arrays with den[0] != 0")
        self.num = num / den[0]
        self.den = den / den[0]
        self.ramp = None if gain_ramp is None else np.asarray(gain_ramp, dtype=float).ravel()
        self._u = np.zeros((self.num.size, n_channels))  # u_k, u_{k-1}, ...
        self._c = np.zeros((max(self.den.size - 1, 1), n_channels))  # c_{k-1}, c_{k-2}, ...
        self.frames = np.zeros(n_channels, dtype=int)
        self.command = np.zeros(n_channels)

    def _gain(self) -> np.ndarray:
        if self.ramp is None or self.ramp.size == 0:
            return np.ones_like(self.command)
        return self.ramp[np.minimum(self.frames, self.ramp.size - 1)]

    def step(self, e: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Feed ``e`` on the channels of ``mask`` (all when ``None``); returns every command."""
        m = np.ones(self.command.size, bool) if mask is None else np.asarray(mask, bool)
        if not m.any():
            return self.command
        u = np.roll(self._u[:, m], 1, axis=0)
        u[0] = self._gain()[m] * np.asarray(e, dtype=float)[m]
        c = self.num @ u
        if self.den.size > 1:
            c = c - self.den[1:] @ self._c[: self.den.size - 1, m]
        hist = np.roll(self._c[:, m], 1, axis=0)
        hist[0] = c
        self._u[:, m] = u
        self._c[:, m] = hist
        self.command = self.command.copy()
        self.command[m] = c
        self.frames[m] += 1
        return self.command
