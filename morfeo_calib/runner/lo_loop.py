"""NGS low-order loop of the runner, from the products (seed Secs. "LO Loop", "Multi-rate
Control and Partial Reconstruction", App. B).

Products: ``lo_reconstructor`` (all sensors valid: ``R[lo_mode, slope]`` [1/rad, mode
units of :data:`~morfeo_calib.tomography.low_order.LO_MODES`], the combiner
``combiner/<DM>`` [m of actuator stroke per unit of LO mode], the tip-tilt DC weights),
``multirate_lut`` (loop ``lo``: one ``R`` per validity pattern, rows of unobserved modes
zero, the 10× rule applied) and ``temporal_filters`` (``lo_tip_tilt`` drives tip and tilt,
``lo_focus`` the other LO modes; num/den in z⁻¹, gain ramp, delay in LO frames).

Each LO cycle (the ``lo_tip_tilt`` rate; 500 Hz = every HO frame on mini) the sensors
whose integration completed since the last cycle deliver
(:class:`~morfeo_calib.runner.ngs_sensors.NGSSensorBank`; mini: LOWFS1/2 every frame,
LOWFS3 every second frame). With ``p`` the validity pattern of the fresh frames and ``s``
their stacked slopes [rad, lenslet axes, zeros where not fresh]:

* modes other than tip/tilt: ``y = R_p s`` (``R_p`` the LUT's matrix for ``p``); the
  modes ``p`` observes step the ``lo_focus`` filter with input ``−y``, the others are
  held (:class:`~morfeo_calib.runner.masked_controller.MaskedController`). Modes whose
  combiner column is zero (field rotation: the derotator's) are not controlled.
* tip/tilt: the multirate complementary filter of
  :mod:`morfeo_calib.multirate.complementary` with the ``lo_tip_tilt`` filter as C_f. The
  *fast* measurement is the tip/tilt of the fastest valid sensors' pattern
  (``R_fast s``); each slower valid sensor ``i`` contributes, when fresh, the tip/tilt of
  its own single-sensor pattern, at its period ``N_i`` in fast cycles, with the DC
  weights of the all-valid pattern's product (fast weight: the sum over the fast
  sensors). The period ratio ``N_i = T_i / T_fast`` need not be an integer (4/4/6 ms:
  ``N = 1.5``): the fusion runs on the fast cycles of the common base period (the HO
  cycle), a slow frame enters at the first fast cycle after it arrived, and its weight
  ``W_i N_i`` keeps the offset's DC balance over the beat period (seed App. B). The
  offset's tracking gain is ``temporal_filters``' ``lo_tip_tilt/tracking_gain``
  (``loops.lo.tracking_gain``, per fast cycle). With no slower valid sensor the
  ``lo_tip_tilt`` filter alone is used. Inputs are multiplied by the ``lo_tip_tilt``
  gain ramp.

The LO mode commands are turned into actuator strokes by the combiner (DMs in
configuration order) and applied after the ``lo_tip_tilt`` delay, in LO frames (a
:class:`~morfeo_calib.control.filters.DelayLine` stepped once per LO cycle, the same rule
as the HO loop and the analysis; held in between). A cycle without fresh fast data holds
every command.
A sensor inhibited (its NGS lost) is dropped from the patterns; when the set of valid
sensors changes the tip/tilt filter is rebuilt for the new groups, continuing from the
command it had reached.

A LO loop faster than the HO loop (seed: 1 ms LO frames for bright NGSs beside the 2 ms
HO cycle) steps ``ticks_per_frame`` times per HO frame
(:func:`~morfeo_calib.runner.ngs_sensors.ticks_per_ho_frame`): the runner feeds it the
geometric slopes of each tick (:class:`~morfeo_calib.runner.loop.ClosedLoop`), sensor
periods and LO cycles counted in ticks.

``forced_patterns`` (``[(first HO frame, pattern), ...]``) forces a validity pattern for
segments of the run (:meth:`~morfeo_calib.runner.ngs_sensors.NGSSensorBank.force`: the
sensors it marks False are treated as lost), so that each look-up-table pattern can be
exercised in closed loop (``pattern_counts`` counts the cycles of each pattern).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.control.filters import DelayLine
from morfeo_calib.control.transfer import TransferFunction
from morfeo_calib.multirate.complementary import ComplementaryFilter
from morfeo_calib.runner.masked_controller import ControllerSpec, MaskedController
from morfeo_calib.runner.ngs_sensors import NGSSensorBank, PatternSchedule, cycle_period
from morfeo_calib.runner.physical_model import PhysicalModel

TIP_TILT = (0, 1)
#: Default tracking gain of the complementary filter's offset, per fast LO cycle
#: (time constant 1/(g·f) = 0.1 s at 500 Hz): ``loops.lo.tracking_gain``'s default.
TRACKING_GAIN = 0.02

Pattern = tuple[bool, ...]


@dataclass(frozen=True, eq=False)
class LOProducts:
    """The LO loop's products (module docstring); ``sensors`` in config order."""

    sensors: tuple[str, ...]
    matrices: dict[Pattern, np.ndarray]  # pattern -> R (n_lo_modes, n_lo_slopes) [1/rad]
    observed: dict[Pattern, tuple[int, ...]]
    dc_weights: np.ndarray  # (n_sensors,) all-valid tip-tilt DC weights, sum 1
    combiner: dict[str, np.ndarray]  # DM -> (n_actuators, n_lo_modes) [m per mode unit]
    tip_tilt: ControllerSpec  # "lo_tip_tilt"
    focus: ControllerSpec  # "lo_focus" (all LO modes but tip/tilt)
    tracking_gain: float = TRACKING_GAIN
    keys: dict[str, str] = field(default_factory=dict)

    @property
    def n_modes(self) -> int:
        return next(iter(self.matrices.values())).shape[0]


class LOLoop:
    """The LO loop on the physical model ``pm`` (module docstring)."""

    def __init__(
        self,
        pm: PhysicalModel,
        products: LOProducts,
        ho_rate_hz: float,
        forced_patterns=None,
        ticks_per_frame: int = 1,
    ) -> None:
        self.pm = pm
        self.p = products
        self.ticks = int(ticks_per_frame)
        if self.ticks < 1:
            raise ValueError(f"ticks_per_frame must be ≥ 1, got {ticks_per_frame!r}")
        clock_hz = ho_rate_hz * self.ticks
        self.bank = NGSSensorBank(pm, list(products.sensors), clock_hz)
        fp = forced_patterns
        self.forced = fp if isinstance(fp, PatternSchedule) or fp is None else PatternSchedule(fp)
        self.cycle = cycle_period(products.tip_tilt.rate_hz, clock_hz)
        n = products.n_modes
        self.combiner = np.zeros((pm.n_commands, n))
        for dm, c in products.combiner.items():
            self.combiner[pm.command_slices[dm]] = c
        self.controlled = np.linalg.norm(self.combiner, axis=0) > 0
        others = self.controlled.copy()
        others[list(TIP_TILT)] = False
        self._others = others
        f = products.focus
        self.focus = MaskedController(f.num, f.den, n, f.gain_ramp)
        self._tt_spec = products.tip_tilt
        self._tt_frames = 0
        self._tt_base = np.zeros(2)
        self._tt_cmd = np.zeros(2)
        self._groups: tuple[Pattern, Pattern, list[int]] | None = None
        self._tt: ComplementaryFilter | MaskedController | None = None
        self.delay = DelayLine(products.tip_tilt.delay_frames, pm.n_commands)
        self.modes = np.zeros(n)
        self.pattern_counts: dict[Pattern, int] = {}
        self.cycles = 0

    # ------------------------------------------------------------------ tip-tilt filter
    def _configure(self, valid: Pattern) -> None:
        per = np.asarray(self.bank.periods)
        v = np.asarray(valid)
        fast_period = int(per[v].min())
        fast = tuple(bool(x) for x in v & (per == fast_period))
        slow = [i for i in range(v.size) if v[i] and not fast[i]]
        slow_n = [float(per[i]) / fast_period for i in slow]  # rational, ≥ 1
        self._groups = (valid, fast, slow)
        self._tt_base = self._tt_cmd.copy()
        s = self._tt_spec
        if slow:
            w = self.p.dc_weights
            weights = [float(sum(w[i] for i in range(v.size) if fast[i]))]
            weights += [float(w[i]) for i in slow]
            weights = list(np.asarray(weights) / np.sum(weights))
            tf = TransferFunction(np.asarray(s.num), np.asarray(s.den))
            self._tt = ComplementaryFilter(tf, slow_n, weights, self.p.tracking_gain, n_modes=2)
        else:
            self._tt = MaskedController(s.num, s.den, 2)

    def _tt_gain(self) -> float:
        r = np.asarray(self._tt_spec.gain_ramp, dtype=float).ravel()
        return 1.0 if r.size == 0 else float(r[min(self._tt_frames, r.size - 1)])

    def _single(self, i: int) -> Pattern:
        return tuple(j == i for j in range(len(self.p.sensors)))

    # ------------------------------------------------------------------ one HO frame
    def step(self, geometric: np.ndarray) -> np.ndarray:
        """Feed tick ``k``'s geometric slopes [rad] (one HO frame, or one of its
        ``ticks_per_frame`` ticks); returns the LO actuator strokes [m] to apply from the
        next tick on (through the delay line, in LO frames). Forced patterns are scheduled
        and observed per HO frame (at its first tick)."""
        if self.forced is not None and self.bank.frame % self.ticks == 0:
            frame = self.bank.frame // self.ticks
            self.bank.force(self.forced.at(frame))
            self.forced.observe(frame, self.bank, geometric)
        self.bank.integrate(geometric)
        k = self.bank.frame - 1
        if (k + 1) % self.cycle == 0:
            self._cycle()
            self.delay.push(self.combiner @ self.modes)
        return self.delay.output

    def _cycle(self) -> None:
        valid = self.bank.valid()
        if not any(valid):
            return
        if self._groups is None or self._groups[0] != valid:
            self._configure(valid)
        assert self._groups is not None and self._tt is not None  # set by _configure
        _, fast, slow = self._groups
        pattern, s = self.bank.take()
        if not all(p for p, f in zip(pattern, fast, strict=True) if f):
            return  # no fresh fast frame this cycle: hold (slow frames wait)
        self.cycles += 1
        self.pattern_counts[pattern] = self.pattern_counts.get(pattern, 0) + 1
        y = self.p.matrices[pattern] @ s
        mask = self._others & np.isin(np.arange(y.size), self.p.observed[pattern])
        cmd = self.focus.step(-y, mask)
        g = self._tt_gain()
        y_fast = (self.p.matrices[fast] @ s)[list(TIP_TILT)]
        if isinstance(self._tt, ComplementaryFilter):
            y_slow = [
                -g * (self.p.matrices[self._single(i)] @ s)[list(TIP_TILT)] if pattern[i] else None
                for i in slow
            ]
            tt = self._tt.step(-g * y_fast, y_slow)
        else:
            tt = self._tt.step(-g * y_fast)
        self._tt_frames += 1
        self._tt_cmd = self._tt_base + tt
        modes = np.where(self._others, cmd, 0.0)
        modes[list(TIP_TILT)] = self._tt_cmd
        self.modes = modes
