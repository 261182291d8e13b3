"""The runner's controllers: a multichannel difference equation whose channels can be
held individually — the package's one controller class,
:class:`~morfeo_calib.control.filters.DiscreteFilter`, with the runner's constructor.

``c_k = Σ b_i u_{k−i} − Σ_{j≥1} a_j c_{k−j}``, ``u_k = g_k e_k`` with the product's gain
ramp ``g``, num/den in increasing powers of z⁻¹ (the ``temporal_filters`` convention).
:meth:`~morfeo_calib.control.filters.DiscreteFilter.step` with a mask updates only those
channels: the others keep their whole state and command (a mode the current
sensor-validity pattern does not observe is *held*, not fed a zero — for an IIR the two
differ); the gain ramp advances with each channel's own updates.
:meth:`~morfeo_calib.control.filters.DiscreteFilter.hold` skips a frame on every channel
(the HO loop while every LGS is inhibited), the ramp advancing.

:class:`ControllerSpec` is one loop of the ``temporal_filters`` product as the runner
reads it (the typed reader of its datasets), from which the controllers are built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from morfeo_calib.control.filters import DiscreteFilter


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """One loop of ``temporal_filters``: num, den, delay [frames], gain ramp, rate [Hz]."""

    num: np.ndarray
    den: np.ndarray
    delay_frames: float
    gain_ramp: np.ndarray
    rate_hz: float

    @classmethod
    def from_product(cls, product: Any, loop: str) -> ControllerSpec:
        """Loop ``loop``'s datasets of a read ``temporal_filters`` product."""
        d = product.datasets
        return cls(
            num=np.asarray(d[f"{loop}/num"].data, dtype=float),
            den=np.asarray(d[f"{loop}/den"].data, dtype=float),
            delay_frames=float(d[f"{loop}/delay_frames"].data),
            gain_ramp=np.asarray(d[f"{loop}/gain_ramp"].data, dtype=float),
            rate_hz=float(d[f"{loop}/rate_hz"].data),
        )

    @property
    def delay(self) -> float:
        """Latency [frames of this loop], as the delay line applies it
        (:class:`~morfeo_calib.control.filters.DelayLine`: fractional, ≥ 1)."""
        return self.delay_frames


class MaskedController(DiscreteFilter):
    """``n_channels`` copies of one num/den filter, each stepped only when measured."""

    def __init__(self, num: np.ndarray, den: np.ndarray, n_channels: int, gain_ramp=None) -> None:
        num = np.atleast_1d(np.asarray(num, dtype=float))
        den = np.atleast_1d(np.asarray(den, dtype=float))
        if num.ndim != 1 or den.ndim != 1 or num.size == 0 or den.size == 0 or den[0] == 0:
            raise ValueError("num and den must be non-empty 1-D arrays with den[0] != 0")
        super().__init__(num, den, n_modes=n_channels, gain_ramp=gain_ramp)
