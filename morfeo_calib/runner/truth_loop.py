"""Ref (truth-sensing) loop of the runner, from the products (seed Sec. "Truth Sensing").

Products: ``multirate_lut`` (loop ``ref``: ``R[layer_mode, slope]`` [m RMS per rad] per
Ref-WFS validity pattern; the all-valid one is the ``ref_reconstructor``), the
``projection`` ``P[dm_mode, layer_mode]`` (with ``virtual_to_physical``'s ``Π`` when not
identity) and ``temporal_filters`` ``ref`` (the integrator, gain 6e-4 per Ref frame at
100 Hz by default, its gain ramp and delay in Ref frames).

Each Ref cycle (``ref/rate_hz``: every 5 HO frames at 100 Hz) takes the Ref WFS frames
delivered since the last cycle (:class:`~morfeo_calib.runner.ngs_sensors.NGSSensorBank`;
mini: REFWFS1/2/3 at 100, 83.3, 41.7 Hz = every 5, 6, 12 HO frames), reconstructs the
layer modes the fresh pattern ``p`` observes, ``w = R_p s`` (m RMS: the science-path
residual in the NGS directions, which the LGS cannot see: NCPA, sodium-profile biases),
and steps the integrator ``x ← x − g·w`` on those modes only (the others are held). The
modal offset in DM modes is ``r = Π P E x`` [m RMS per DM mode], ``E`` placing the Ref
modes (the first ``modes_per_layer`` of each layer's basis) in the stacked layer basis
of ``P``; it acts after the ``ref`` delay.

The offset enters the HO loop as a *modal* offset (seed: ``c(k) = f·Δc(k) + r(k)``): with
the POLC law the HO residual is ``e = −Mc·s − H·m + r``, so that the HO loop settles on
its pseudo-open-loop estimate plus ``r`` (1:1, not through the tomographic
reconstructor); with the integrator law, which has no pseudo-open-loop reference, it is
the equivalent slope reference ``e = −Mc·(s − D_DM·r)``.

``forced_patterns`` (``[(first HO frame, pattern), ...]``) forces a Ref validity pattern
for segments of the run, as for the LO loop (:mod:`~morfeo_calib.runner.lo_loop`).

Time constant: an integrator of gain ``g`` at rate ``f`` on a unit plant removes a static
offset as ``(1 − g)^n`` after ``n`` frames, i.e. ``τ = 1/(g·f)``: 16.7 s for 6e-4 at
100 Hz (bandwidth ``g·f/2π`` ≈ 0.01 Hz, the seed's), three to four decades below the HO
loop's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.control.filters import DelayLine
from morfeo_calib.runner.masked_controller import ControllerSpec, MaskedController
from morfeo_calib.runner.ngs_sensors import NGSSensorBank, PatternSchedule, cycle_period
from morfeo_calib.runner.physical_model import PhysicalModel

Pattern = tuple[bool, ...]


@dataclass(frozen=True, eq=False)
class TruthProducts:
    """The Ref loop's products (module docstring); ``sensors`` in config order."""

    sensors: tuple[str, ...]
    matrices: dict[Pattern, np.ndarray]  # pattern -> R (n_ref_modes, n_ref_slopes) [m/rad]
    observed: dict[Pattern, tuple[int, ...]]
    to_dm: np.ndarray  # Π P E (n_dm_modes, n_ref_modes) [m/m]
    controller: ControllerSpec  # "ref"
    keys: dict[str, str] = field(default_factory=dict)
    #: ``observer(frame, r)`` after each Ref cycle: HO frames so far and the offset ``r``
    #: [m, DM modes] from the next HO frame on (the telemetry of :mod:`~morfeo_calib.
    #: runner.ref_telemetry`); ``None``: nothing recorded.
    observer: Callable[[int, np.ndarray], None] | None = None

    @property
    def time_constant_s(self) -> float:
        """``1/(g·f)`` of the integrator (``num[0]`` as ``g``) [s] (module docstring)."""
        return 1.0 / (float(np.sum(self.controller.num)) * self.controller.rate_hz)


def layer_embedding(modes_per_layer, layer_sizes) -> np.ndarray:
    """``E`` (n_layer_modes, n_ref_modes): the first ``modes_per_layer[i]`` modes of each
    layer placed in the stacked layer basis of sizes ``layer_sizes``."""
    e = np.zeros((int(np.sum(layer_sizes)), int(np.sum(modes_per_layer))))
    row = col = 0
    for n, size in zip(modes_per_layer, layer_sizes, strict=True):
        if n > size:
            raise ValueError(f"{n} Ref modes on a layer of {size} modes")
        e[row : row + n, col : col + n] = np.eye(n)
        row += size
        col += n
    return e


class TruthLoop:
    """The Ref loop on the physical model ``pm`` (module docstring)."""

    def __init__(
        self,
        pm: PhysicalModel,
        products: TruthProducts,
        ho_rate_hz: float,
        forced_patterns=None,
    ) -> None:
        self.p = products
        self.bank = NGSSensorBank(pm, list(products.sensors), ho_rate_hz)
        fp = forced_patterns
        self.forced = fp if isinstance(fp, PatternSchedule) or fp is None else PatternSchedule(fp)
        spec = products.controller
        self.cycle = cycle_period(spec.rate_hz, ho_rate_hz)
        n = products.to_dm.shape[1]
        self.ctl = MaskedController(spec.num, spec.den, n, spec.gain_ramp)
        n_dm = products.to_dm.shape[0]
        self.delay = DelayLine(spec.delay_frames, n_dm)  # in Ref frames
        self.offset = np.zeros(n_dm)
        self.pattern_counts: dict[Pattern, int] = {}

    def step(self, geometric: np.ndarray) -> np.ndarray:
        """Feed HO frame ``k``'s geometric slopes [rad]; returns the modal offset ``r`` [m,
        DM modes] that applies at the next HO frame."""
        if self.forced is not None:
            self.bank.force(self.forced.at(self.bank.frame))
            self.forced.observe(self.bank.frame, self.bank, geometric)
        self.bank.integrate(geometric)
        if self.bank.frame % self.cycle == 0:
            pattern, s = self.bank.take()
            if any(pattern):
                self.pattern_counts[pattern] = self.pattern_counts.get(pattern, 0) + 1
                w = self.p.matrices[pattern] @ s
                mask = np.isin(np.arange(w.size), self.p.observed[pattern])
                x = self.ctl.step(-w, mask)
            else:
                x = self.ctl.command
            self.offset = self.delay.push(self.p.to_dm @ x)
            if self.p.observer is not None:
                self.p.observer(self.bank.frame, self.offset)
        return self.offset
