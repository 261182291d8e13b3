"""Closed HO loop of the products under test on the runner's independent physical model.

Structure: :class:`ClosedLoop` holds the loop's state and runs one frame per
:meth:`ClosedLoop.step`; :class:`LoopMetrics` accumulates the figures
(:class:`LoopResult`); the products come typed from :mod:`~morfeo_calib.runner.
loop_products`; every controller is the package's one difference-equation class
(:class:`~morfeo_calib.runner.masked_controller.MaskedController`, a
:class:`~morfeo_calib.control.filters.DiscreteFilter`). :func:`run_loop` is the loop run
to its planned length, with the options as keywords.

Every frame ``k`` (HO rate, ``t_k = k / rate``) the physical model
(:class:`~morfeo_calib.runner.physical_model.PhysicalModel`) measures the LGS WFS slopes
``s_k`` from its own screens and the DM shape applied at that frame (noise, inhibition
and sodium focus included). The products turn them into a DM-mode residual ``e_k``
(``command_matrix`` ``Mc``, F_TTF inside; the DM OPD *adds* to the atmosphere's, hence
the minus signs), by the configured ``loops.ho.law``:

* ``integrator``: ``e_k = −Mc·s_k``, so that the integrator below is
  ``c ← c − g·M2C·Mc·s``;
* ``polc`` (pseudo-open loop, the seed's law): ``e_k = −Mc·s_k − H·m_k^applied`` with
  ``H = I − P R D_DM`` of the ``polc`` product and ``m^applied`` the DM modes applied
  when ``s_k`` was measured. It is ``−Mc·(s_k − D_DM m^applied) − m^applied``: the
  pseudo-open-loop estimate minus what is applied, so that modes the LGSs cannot see
  (``Mc·D_DM ≈ 0``: the tip-tilt/focus/plate-scale family filtered by F_TTF) are not
  integrated without bound. With ``Mc·D_DM = I`` both laws are the same.

The controller of ``temporal_filters`` (``ho/num``, ``ho/den``, ``ho/gain_ramp``) maps
``e_k`` to the DM-mode command by the generic difference equation

    m_k = Σ_i b_i · g_{k−i} e_{k−i} − Σ_{j≥1} a_j m_{k−j}

(the product's convention: num/den in increasing powers of z⁻¹, den[0] = 1, the ramped
gain ``g`` multiplying the controller input; the integrator is ``num = [g], den = [1,
−1]``), so an IIR works too. The actuator commands are ``M2C_blockdiag · m``
(``modal_basis`` ``<DM>/m2c``, DMs in configuration order). The latency
``ho/delay_frames`` (≥ 1, fractional allowed) is a command delay line
(:class:`~morfeo_calib.control.filters.DelayLine`): for an integer delay ``m_k`` is
applied from frame ``k + delay`` on; for ``n + f`` the DM holds the mean
``(1 − f)·m_{k−n} + f·m_{k−n−1}`` during frame ``k`` — the plant is ``z^−delay`` exactly as
in the product's loop analysis (one rule: :func:`~morfeo_calib.control.transfer.delay_taps`).

While *every* LGS WFS is inhibited (no laser propagation) the HO controller is held
(:meth:`LinearController.hold`): the DM shape stays as it was — with the integrator law
the zero slopes would do the same, with POLC they would not (``−H·m`` is no estimate).
A partial inhibition feeds the inhibited WFSs' zero slopes through ``Mc``.

Tip-tilt and focus are filtered out of the LGS slopes by ``Mc``. The NGS loops, when
``ngs_tip_tilt`` is set:

* when the store holds the LO products (``lo_reconstructor``, the ``lo`` patterns of
  ``multirate_lut``; :attr:`LoopProducts.lo`), the LO loop *of the products*
  (:mod:`morfeo_calib.runner.lo_loop`): multirate LO WFS frames, the look-up table's
  reconstructor for each cycle's validity pattern, the ``lo_tip_tilt`` IIR through the
  multirate complementary filter for tip/tilt, ``lo_focus`` for focus and plate scale,
  the products' combiner to the DMs;
  a LO loop or LO WFS faster than the HO loop (1 ms frames beside the 2 ms HO cycle, the
  seed's bright-NGS setting) makes the runner tick several times per HO frame
  (:func:`~morfeo_calib.runner.ngs_sensors.ticks_per_ho_frame`): each tick has its own
  atmosphere and LO strokes and steps the LO loop; the HO commands are held over the HO
  frame and the LGS slopes are the mean over its ticks;
* otherwise (or with ``lo_loop=False``) the legacy tip-tilt loop of the runner's own: the
  LO WFS slopes → M4 tip/tilt (the first two M4 modes of ``modal_basis``) by the
  least-squares inverse of the LO response to those two modes *in the physical model* (a
  calibration of the runner's truth, not a product), with the ``lo_tip_tilt`` controller
  and delay of ``temporal_filters``, every LO WFS read every HO frame.

The Ref truth-sensing loop (:mod:`morfeo_calib.runner.truth_loop`, when the store holds
the ``ref`` patterns of ``multirate_lut`` and ``truth_loop`` is set) adds its modal offset
``r`` to the HO residual: ``e_k = −Mc·s_k − H·m_k^applied + r_k`` (POLC) or
``e_k = −Mc·(s_k − D_DM·r_k)`` (integrator). ``lgs_slope_bias`` [rad, the LGS slope
vector] is a static bias added to every LGS frame read (an LGS-path NCPA or sodium-profile
bias: seen by the LGS only). Science metrics are reported both total and with the
tip-tilt (least-squares plane of each direction's residual) removed.

Metrics (:class:`LoopResult`): time averages over the frames after ``settle_frames`` of
the residual variance per science direction (the WFE is the square root of that mean),
the K-band Maréchal Strehl of the averaged WFE, DM strokes (RMS and max per DM of the
applied commands over the averaging window), and stability indicators: command-norm and
residual growth (RMS over the last quarter of the averaging window / RMS over its first
quarter), and the Welch PSD of the HO modal residual — all running accumulators
(:mod:`~morfeo_calib.runner.loop_metrics`), so the loop's memory does not grow with the
number of frames (the reported time series is block-averaged beyond
:data:`SERIES_CAPACITY` samples). A run
whose command leaves ``divergence_stroke_m`` or turns non-finite stops there and is
flagged ``diverged``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from morfeo_calib.control.filters import DelayLine
from morfeo_calib.runner.lo_loop import LOLoop, Pattern
from morfeo_calib.runner.loop_metrics import PSD, DecimatedSeries, QuarterGrowth, WelchPSD
from morfeo_calib.runner.loop_products import (  # noqa: F401  (the loop's product layer)
    GATE_STAGES,
    ControllerSpec,
    LoopProducts,
    ProductKeys,
    load_lo_products,
    load_products,
    load_truth_products,
    planned_keys,
)
from morfeo_calib.runner.masked_controller import MaskedController
from morfeo_calib.runner.ngs_sensors import ticks_per_ho_frame
from morfeo_calib.runner.physical_model import PhysicalModel
from morfeo_calib.runner.science import ScienceResult, marechal_strehl
from morfeo_calib.runner.truth_loop import TruthLoop

NM = 1e-9
#: Science samples kept whole in :attr:`LoopResult.time_s` (block means beyond).
SERIES_CAPACITY = 4096
#: Welch segment of the modal residual PSD [frames] (at most; the run's length if shorter).
PSD_SEGMENT = 128


#: The HO (and legacy tip-tilt) controller: the package's one difference-equation class
#: (:class:`~morfeo_calib.control.filters.DiscreteFilter` with the runner's constructor,
#: ``LinearController(num, den, n_channels, gain_ramp)``; ``hold()`` skips a frame).
LinearController = MaskedController


@dataclass(frozen=True, eq=False)
class LoopResult:
    """Outcome of :func:`run_loop` (module docstring); WFEs in nm, strokes in nm."""

    labels: tuple[str, ...]
    theta_arcsec: np.ndarray  # (n_dir, 2)
    in_field: np.ndarray
    wfe_nm: np.ndarray  # closed loop, time-averaged, per direction
    wfe_tt_removed_nm: np.ndarray
    open_loop_wfe_nm: np.ndarray
    open_loop_wfe_tt_removed_nm: np.ndarray
    strehl: np.ndarray  # K band, of wfe_nm
    strehl_tt_removed: np.ndarray
    stroke_rms_nm: dict[str, float]
    stroke_max_nm: dict[str, float]
    command_growth: float
    residual_growth: float
    diverged: bool
    frames_run: int
    settle_frames: int
    #: Science sample times [s] and the field's TT-removed WFE [nm] (RMS over the field
    #: directions) at each: exact up to SERIES_CAPACITY samples, block means beyond
    #: (:class:`~morfeo_calib.runner.loop_metrics.DecimatedSeries`).
    time_s: np.ndarray
    field_wfe_tt_removed_nm_series: np.ndarray
    final_commands: np.ndarray | None = None  # actuators applied at the last frame [m]
    ngs: dict = field(default_factory=dict)  # which NGS loops ran, LUT pattern counts
    #: Welch PSD [m²/Hz] of the HO modal residual ``e`` (per DM mode) after settling:
    #: what the HO controller integrates (POLC: the pseudo-open-loop estimate minus the
    #: applied command), for the modal PSDs of the report; None when the series is
    #: shorter than 16 frames or not finite.
    modal_residual_psd: PSD | None = None
    rate_hz: float = 0.0
    dm_modes: dict[str, slice] = field(default_factory=dict)  # columns of each DM's modes
    #: field RMS of the closed-loop tip-tilt (plane) part [nm], per science sample
    field_tip_tilt_nm_series: np.ndarray | None = None

    def field_mean(self, values: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.asarray(values)[self.in_field] ** 2)))

    @property
    def tip_tilt_nm(self) -> np.ndarray:
        """Closed-loop tip-tilt (plane) part of the WFE per direction [nm] (inf if diverged)."""
        return _quadrature_difference(self.wfe_nm, self.wfe_tt_removed_nm)

    @property
    def open_loop_tip_tilt_nm(self) -> np.ndarray:
        """Open-loop tip-tilt part of the WFE per direction [nm]."""
        return _quadrature_difference(self.open_loop_wfe_nm, self.open_loop_wfe_tt_removed_nm)


def _quadrature_difference(total: np.ndarray, part: np.ndarray) -> np.ndarray:
    """``sqrt(total² − part²)`` (≥ 0), inf where ``total`` is not finite."""
    total, part = np.asarray(total, float), np.asarray(part, float)
    with np.errstate(invalid="ignore"):
        d = np.sqrt(np.maximum(total**2 - part**2, 0.0))
    return np.where(np.isfinite(total), d, np.inf)


def lo_tip_tilt_reconstructor(
    pm: PhysicalModel, m2c_m4: np.ndarray, dm_name: str
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """LO WFS names, the (2, n_lo_slopes) least-squares inverse of the LO response to the
    first two modes of ``dm_name`` in the physical model, and those modes' actuator
    vectors (n_actuators, 2)."""
    names = [s.name for s in pm.wfs if s.kind == "lo"]
    zero = [np.zeros_like(w) for w in pm.layer_opd(0.0)]
    cols = pm.command_slices[dm_name]
    resp = []
    for j in range(2):
        c = np.zeros(pm.n_commands)
        c[cols] = m2c_m4[:, j] * 1e-7
        g = pm.geometric_slopes(0.0, c, zero)
        resp.append(np.concatenate([g[pm.slope_slices[n]] for n in names]) / 1e-7)
    d = np.column_stack(resp)
    return names, np.linalg.pinv(d), m2c_m4[:, :2]


def _tt_plane_cov(pm: PhysicalModel) -> np.ndarray:
    p = pm.science_pupil
    return np.cov(np.vstack([p.x, p.y]), bias=True)


@dataclass(frozen=True)
class LoopOptions:
    """How :class:`ClosedLoop` runs (the keywords of :func:`run_loop`, which documents
    them): settling, sampling of the science metrics, which NGS loops run, the
    divergence threshold [m] and a frozen atmosphere."""

    settle_frames: int | None = None
    science_every: int = 2
    open_loop_every: int = 10
    ngs_tip_tilt: bool = True
    lo_loop: bool = True
    truth_loop: bool = True
    divergence_stroke_m: float = 1e-4
    frozen: bool = False
    #: forced LO / Ref validity patterns: ``[(first HO frame, pattern), ...]`` or a
    #: :class:`~morfeo_calib.runner.ngs_sensors.PatternSchedule` (None: none forced)
    lo_patterns: Any = None
    ref_patterns: Any = None


@dataclass(frozen=True, eq=False)
class Injections:
    """What the loop's controllers do not know about (:func:`run_loop`): static biases
    (LGS slopes [rad], every WFS's geometric slopes [rad], a modal offset [m]) and
    per-frame signals (``probe(k)``: actuator strokes [m]; ``lgs_disturbance(k)``: the
    model's LGS state, and LGS slopes [rad] or None)."""

    lgs_slope_bias: np.ndarray | None = None
    geometric_bias: np.ndarray | None = None
    modal_offset: np.ndarray | None = None
    probe: Callable[[int], np.ndarray] | None = None
    lgs_disturbance: Callable[[int], np.ndarray | None] | None = None


@dataclass(frozen=True)
class LoopHooks:
    """Telemetry callbacks: ``on_frame(k, commands)`` (HO actuator commands [m] just
    computed), ``on_measurement(k, slopes)`` (the frame's LGS slopes [rad]) and
    ``on_science(k, t, strokes)`` (at each science sample, the actuator strokes [m, all
    DMs] the science residual is evaluated with)."""

    on_frame: Callable[[int, np.ndarray], None] | None = None
    on_measurement: Callable[[int, np.ndarray], None] | None = None
    on_science: Callable[[int, float, np.ndarray], None] | None = None


class LoopMetrics:
    """The loop's metrics as running accumulators (module docstring): per-direction
    variance sums (closed loop, TT removed, open loop), DM strokes, the command-norm and
    field-residual quarter growths, the modal residual's Welch PSD and the decimated
    field series. Memory independent of the number of frames."""

    def __init__(
        self,
        pm: PhysicalModel,
        n_modes: int,
        rate_hz: float,
        steps: int,
        settle_frames: int,
        science_every: int,
    ) -> None:
        self.pm = pm
        n_dir = len(pm.directions)
        self._cov = _tt_plane_cov(pm)
        self.acc = np.zeros(n_dir)
        self.acc_tt = np.zeros(n_dir)
        self.acc_ol = np.zeros(n_dir)
        self.acc_ol_tt = np.zeros(n_dir)
        self.n_sci = self.n_ol = 0
        n_after = max(steps - settle_frames, 0)
        self.field_series = DecimatedSeries(SERIES_CAPACITY)
        self.tip_tilt_series = DecimatedSeries(SERIES_CAPACITY)
        self.field_growth = QuarterGrowth(len(range(settle_frames, steps, science_every)))
        self.command_growth = QuarterGrowth(n_after)
        self.modal_psd = WelchPSD(n_modes, rate_hz, n_after, PSD_SEGMENT)
        self.stroke_acc = {d.name: 0.0 for d in pm.dms}
        self.stroke_max = {d.name: 0.0 for d in pm.dms}
        self.n_stroke = 0

    def _tt_removed_var(self, res: ScienceResult) -> np.ndarray:
        t = res.tip_tilt_rad
        plane = np.einsum("dk,kl,dl->d", t, self._cov, t)
        return np.maximum(res.wfe_m**2 - plane, 0.0)

    def frame(self, e: np.ndarray, commands: np.ndarray) -> None:
        """A frame after settling: the HO residual ``e`` [m, DM modes] and ``M2C·m`` [m]."""
        self.modal_psd.push(e)
        self.command_growth.push(float(np.linalg.norm(commands)))

    def science(self, t: float, res: ScienceResult, applied: np.ndarray) -> None:
        """A closed-loop science sample at ``t`` [s] with the actuators ``applied`` [m]."""
        pm = self.pm
        self.acc += res.wfe_m**2
        v_tt = self._tt_removed_var(res)
        self.acc_tt += v_tt
        self.n_sci += 1
        field_rms = float(np.sqrt(np.mean(v_tt[pm.directions.in_field])))
        self.field_series.push(t, field_rms)
        v_plane = np.maximum(res.wfe_m**2 - v_tt, 0.0)[pm.directions.in_field]
        self.tip_tilt_series.push(t, float(np.sqrt(np.mean(v_plane))))
        self.field_growth.push(field_rms)
        for d in pm.dms:
            x = applied[pm.command_slices[d.name]]
            self.stroke_acc[d.name] += float(np.mean(x**2))
            self.stroke_max[d.name] = max(self.stroke_max[d.name], float(np.max(np.abs(x))))
        self.n_stroke += 1

    def open_loop(self, res: ScienceResult) -> None:
        """An open-loop science sample (the atmosphere alone)."""
        self.acc_ol += res.wfe_m**2
        self.acc_ol_tt += self._tt_removed_var(res)
        self.n_ol += 1

    def result(
        self,
        products: LoopProducts,
        *,
        diverged: bool,
        frames_run: int,
        settle_frames: int,
        final_commands: np.ndarray,
        ngs: dict,
    ) -> LoopResult:
        pm = self.pm
        n_dir = len(pm.directions)
        inf = np.full(n_dir, math.inf)
        if diverged or self.n_sci == 0:
            wfe = wfe_tt = inf
            stroke_rms = {d: math.inf for d in self.stroke_acc}
            stroke_mx = {d: math.inf for d in self.stroke_acc}
            growth = res_growth = math.inf
        else:
            wfe = np.sqrt(self.acc / self.n_sci) / NM
            wfe_tt = np.sqrt(self.acc_tt / self.n_sci) / NM
            stroke_rms = {d: math.sqrt(v / self.n_stroke) / NM for d, v in self.stroke_acc.items()}
            stroke_mx = {d: v / NM for d, v in self.stroke_max.items()}
            growth = self.command_growth.value()
            res_growth = self.field_growth.value()
        ol = np.sqrt(self.acc_ol / self.n_ol) / NM if self.n_ol else inf
        ol_tt = np.sqrt(self.acc_ol_tt / self.n_ol) / NM if self.n_ol else inf
        lam = pm.options.science_wavelength_m
        times, field_values = self.field_series.arrays()
        _, tip_tilt_values = self.tip_tilt_series.arrays()
        return LoopResult(
            labels=pm.directions.labels,
            theta_arcsec=pm.directions.theta / (math.pi / 180 / 3600),
            in_field=pm.directions.in_field.copy(),
            wfe_nm=wfe,
            wfe_tt_removed_nm=wfe_tt,
            open_loop_wfe_nm=ol,
            open_loop_wfe_tt_removed_nm=ol_tt,
            strehl=marechal_strehl(wfe * NM, lam),
            strehl_tt_removed=marechal_strehl(wfe_tt * NM, lam),
            stroke_rms_nm=stroke_rms,
            stroke_max_nm=stroke_mx,
            command_growth=growth,
            residual_growth=res_growth,
            diverged=diverged,
            frames_run=frames_run,
            settle_frames=settle_frames,
            time_s=times,
            field_wfe_tt_removed_nm_series=field_values / NM,
            field_tip_tilt_nm_series=tip_tilt_values / NM,
            final_commands=final_commands,
            ngs=ngs,
            modal_residual_psd=self.modal_psd.result(),
            rate_hz=float(self.modal_psd.fs),
            dm_modes=_mode_slices(products),
        )


class ClosedLoop:
    """The closed loop of ``products`` on the physical model ``pm``, one frame per
    :meth:`step` (module docstring; :func:`run_loop` documents the options).

    State: the HO controller (:class:`~morfeo_calib.runner.masked_controller.
    MaskedController`) and its delay line, the NGS loops (the products' LO loop, or the
    runner's tip-tilt loop; the Ref loop), the actuators applied during the next frame;
    the metrics (:class:`LoopMetrics`). ``steps`` is the planned run length (it fixes the
    settling default and the metrics' quarters); :meth:`run` steps to it, or to the
    divergence, and returns :meth:`result`.
    """

    def __init__(
        self,
        pm: PhysicalModel,
        products: LoopProducts,
        steps: int,
        options: LoopOptions | None = None,
        injections: Injections | None = None,
        hooks: LoopHooks | None = None,
    ) -> None:
        opt = options or LoopOptions()
        inj = injections or Injections()
        self.pm, self.products, self.options = pm, products, opt
        self.injections = inj
        self.hooks = hooks or LoopHooks()
        cfg = pm.cfg
        if steps < 8:
            raise ValueError("the loop needs at least 8 frames")
        self.steps = int(steps)
        lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
        n_lgs = sum(pm.slope_slices[n].stop - pm.slope_slices[n].start for n in lgs)
        if products.mc.shape[1] != n_lgs:
            raise ValueError(f"Mc has {products.mc.shape[1]} slope columns, the LGS WFSs {n_lgs}")
        for d in pm.dms:
            m = products.m2c[d.name]
            if m.shape[0] != d.n_actuators:
                raise ValueError(f"{d.name}/m2c has {m.shape[0]} actuators, the DM {d.n_actuators}")
        b = products.m2c_blockdiag()  # (n_actuators, n_dm_modes)
        if b.shape[1] != products.mc.shape[0]:
            raise ValueError(
                f"Mc has {products.mc.shape[0]} DM modes, the modal bases {b.shape[1]}"
            )
        n_modes = b.shape[1]
        if products.law not in ("integrator", "polc"):
            raise ValueError(f"unknown HO control law {products.law!r}")
        polc = products.law == "polc"
        if polc and (products.h is None or products.h.shape != (n_modes, n_modes)):
            raise ValueError(f"the POLC law needs H of shape ({n_modes}, {n_modes})")
        rate = products.ho.rate_hz
        self.dt = 1.0 / rate
        if not opt.frozen and steps * self.dt > pm.options.duration_s + 1e-12:
            raise ValueError(
                f"{steps} frames at {rate:g} Hz exceed the screens' duration "
                f"{pm.options.duration_s:g} s (RunnerOptions.duration_s)"
            )
        settle = opt.settle_frames
        if settle is None:
            settle = min(products.ho.gain_ramp.size + steps // 4, steps // 2)
        self.settle_frames = int(settle)
        self.lgs, self.b, self.n_modes, self.polc = lgs, b, n_modes, polc
        self.ho = MaskedController(products.ho.num, products.ho.den, n_modes, products.ho.gain_ramp)
        self.fifo = DelayLine(products.ho.delay_frames, n_modes)

        ngs = opt.ngs_tip_tilt
        self.lo_on = bool(ngs and opt.lo_loop and products.lo is not None)
        self.lo = None
        self.ticks = 1  # runner ticks per HO frame (> 1: a LO loop faster than the HO loop)
        if products.lo is not None and self.lo_on:
            lo_rates = [products.lo.tip_tilt.rate_hz]
            lo_rates += [pm.wfs_by_name(n).config.frame_rate_hz for n in products.lo.sensors]
            self.ticks = ticks_per_ho_frame(lo_rates, rate)
            self.lo = LOLoop(pm, products.lo, rate, opt.lo_patterns, self.ticks)
        self.lo_out = np.zeros(pm.n_commands)  # the LO strokes acting (ticks > 1)
        self.tt_on = bool(ngs and not self.lo_on and products.lo_tip_tilt is not None and cfg.dms)
        truth_on = bool(opt.truth_loop and products.truth is not None)
        if truth_on and not polc and products.d_dm is None:
            truth_on = False  # the integrator law needs D_DM for the Ref offset's slopes
        self.truth_on = truth_on
        self.truth = (
            TruthLoop(pm, products.truth, rate, opt.ref_patterns)
            if products.truth is not None and truth_on
            else None
        )
        self.r_off = np.zeros(n_modes)
        mo = inj.modal_offset
        self.preset = np.zeros(n_modes) if mo is None else np.ravel(mo).astype(float)
        if self.preset.size != n_modes:
            raise ValueError(f"modal_offset has {self.preset.size} values, the DM modes {n_modes}")
        if mo is not None and not polc and products.d_dm is None:
            raise ValueError("a modal offset with the integrator law needs the products' D_DM")
        self.offset_on = truth_on or mo is not None
        if inj.geometric_bias is not None and np.shape(inj.geometric_bias) != (pm.n_slopes,):
            raise ValueError(f"geometric_bias must have {pm.n_slopes} values")
        if products.truth is not None and truth_on and products.truth.to_dm.shape[0] != n_modes:
            raise ValueError(f"the Ref offset has {products.truth.to_dm.shape[0]} DM modes")
        self.bias = None
        self.lgs_rows = [(n, pm.slope_slices[n].stop - pm.slope_slices[n].start) for n in lgs]
        if inj.lgs_slope_bias is not None:
            self.bias = np.asarray(inj.lgs_slope_bias, dtype=float).ravel()
            if self.bias.size != n_lgs:
                raise ValueError(
                    f"lgs_slope_bias has {self.bias.size} values, the LGS slopes {n_lgs}"
                )
        if self.tt_on and products.lo_tip_tilt is not None:
            tt_dm = cfg.dms[0].name
            self.lo_names, self.r_tt, self.tt_vec = lo_tip_tilt_reconstructor(
                pm, products.m2c[tt_dm], tt_dm
            )
            spec = products.lo_tip_tilt
            self.tt_ctl = MaskedController(spec.num, spec.den, 2, spec.gain_ramp)
            self.tt_fifo = DelayLine(spec.delay_frames, 2)
            self.tt_cols = pm.command_slices[tt_dm]
        self.metrics = LoopMetrics(
            pm, n_modes, rate, self.steps, self.settle_frames, opt.science_every
        )
        self.applied = np.zeros(pm.n_commands)
        self.applied_m = np.zeros(n_modes)
        self.k = 0
        self.diverged = False
        self._opd_frozen = pm.layer_opd(0.0) if opt.frozen else None

    @property
    def frames_run(self) -> int:
        return self.k

    def _lgs_frame(self, geo: np.ndarray, extra: np.ndarray | None) -> np.ndarray:
        """The LGS slopes [rad] of this frame: read, with the static bias and the
        disturbance ``extra`` on every non-inhibited LGS WFS."""
        pm = self.pm
        s = pm.read(geo, wfs_names=self.lgs)
        if self.bias is not None or extra is not None:
            live = np.repeat([not pm.wfs_by_name(n).inhibited for n, _ in self.lgs_rows],
                             [size for _, size in self.lgs_rows])  # fmt: skip
            if self.bias is not None:
                s = s + np.where(live, self.bias, 0.0)
            if extra is not None:
                s = s + np.where(live, np.asarray(extra, dtype=float).ravel(), 0.0)
        return s

    def _residual(self, s: np.ndarray) -> np.ndarray:
        """The HO modal residual ``e`` [m] of the LGS slopes ``s`` (module docstring)."""
        p = self.products
        if self.offset_on and not self.polc:
            assert p.d_dm is not None
            e = -(p.mc @ (s - p.d_dm @ (self.r_off + self.preset)))
        else:
            e = -(p.mc @ s)
        if self.polc:
            assert p.h is not None
            e -= p.h @ self.applied_m
            if self.offset_on:
                e += self.r_off + self.preset
        return e

    def _lo_ticks(self, t: float, on_dm: np.ndarray, opd) -> np.ndarray:
        """HO frame ``k``'s geometric slopes when the LO loop runs ``ticks`` times per HO
        frame: tick ``j`` (at ``t + j·dt/ticks``) sees the atmosphere of its time and the
        commands held over the HO frame plus the LO strokes of that tick, and steps the LO
        loop (whose output acts from the next tick on); the LGS WFSs integrate over the HO
        frame, so the frame's slopes are the mean over its ticks."""
        pm, lo, bias = self.pm, self.lo, self.injections.geometric_bias
        assert lo is not None
        held = on_dm - self.lo_out
        acc = np.zeros(pm.n_slopes)
        for j in range(self.ticks):
            tj = t if self.options.frozen else t + j * self.dt / self.ticks
            oj = opd if j == 0 or self._opd_frozen is not None else pm.layer_opd(tj)
            g = pm.geometric_slopes(tj, held + self.lo_out, oj)
            acc += g
            self.lo_out = lo.step(g if bias is None else g + bias)
        return acc / self.ticks

    def step(self) -> bool:
        """Run frame ``k`` (then ``k + 1``); False once the loop has diverged."""
        if self.diverged:
            return False
        if self.k >= self.steps:
            raise RuntimeError(f"the loop was planned for {self.steps} frames")
        pm, opt, inj, hooks = self.pm, self.options, self.injections, self.hooks
        k = self.k
        t = 0.0 if opt.frozen else k * self.dt
        opd = self._opd_frozen if self._opd_frozen is not None else pm.layer_opd(t)
        on_dm = self.applied if inj.probe is None else self.applied + inj.probe(k)
        if self.ticks > 1:
            geo = self._lo_ticks(t, on_dm, opd)
        else:
            geo = pm.geometric_slopes(t, on_dm, opd)
        if inj.geometric_bias is not None:
            geo = geo + inj.geometric_bias
        extra = None if inj.lgs_disturbance is None else inj.lgs_disturbance(k)
        s = self._lgs_frame(geo, extra)
        if hooks.on_measurement is not None:
            hooks.on_measurement(k, s)
        if all(pm.wfs_by_name(n).inhibited for n in self.lgs):
            m = self.ho.hold()  # no LGS measurement this frame: the HO command is held
            e = np.zeros(self.n_modes)
        else:
            e = self._residual(s)
            m = self.ho.step(e)
        # The delay line: what acts during the next frame (plant z^-delay, the one
        # delay rule of control.transfer.delay_taps, fractional delays included).
        nxt_m = self.fifo.push(m)
        c = self.b @ m
        nxt = self.b @ nxt_m
        if self.tt_on:
            lo_s = pm.read(geo, wfs_names=self.lo_names)
            nxt[self.tt_cols] += self.tt_vec @ self.tt_fifo.push(
                self.tt_ctl.step(-(self.r_tt @ lo_s))
            )
        if self.lo is not None:
            nxt = nxt + (self.lo.step(geo) if self.ticks == 1 else self.lo_out)
        if self.truth is not None:
            self.r_off = self.truth.step(geo)
        self.k = k + 1
        after = k >= self.settle_frames
        if after:
            self.metrics.frame(e, c)
        if hooks.on_frame is not None:
            hooks.on_frame(k, c)
        if not np.all(np.isfinite(nxt)) or np.max(np.abs(nxt)) > opt.divergence_stroke_m:
            self.diverged = True
            return False
        if after and (k - self.settle_frames) % opt.science_every == 0:
            self.metrics.science(t, pm.science(t, on_dm, opd), self.applied)
            if hooks.on_science is not None:
                hooks.on_science(k, t, on_dm)
        if after and (k - self.settle_frames) % opt.open_loop_every == 0:
            self.metrics.open_loop(pm.science(t, None, opd))
        self.applied = nxt
        self.applied_m = nxt_m
        return True

    def run(self) -> LoopResult:
        """Step to the planned length (or the divergence); :meth:`result`."""
        while self.k < self.steps and self.step():
            pass
        return self.result()

    def ngs_summary(self) -> dict:
        """Which NGS loops ran, their look-up table pattern counts, the Ref offset."""
        ngs: dict = {
            "lo_loop": "products" if self.lo_on else ("runner_tip_tilt" if self.tt_on else "off"),
            "truth_loop": self.truth_on,
        }
        if self.lo is not None:
            ngs["lo_patterns"] = {_pattern_label(p): n for p, n in self.lo.pattern_counts.items()}
        if self.truth is not None:
            ngs["ref_patterns"] = {
                _pattern_label(p): n for p, n in self.truth.pattern_counts.items()
            }
            ngs["ref_offset_rms_m"] = float(np.sqrt(np.mean(self.r_off**2)))
        return ngs

    def result(self) -> LoopResult:
        """The metrics of the frames run so far (:class:`LoopResult`)."""
        return self.metrics.result(
            self.products,
            diverged=self.diverged,
            frames_run=self.k,
            settle_frames=self.settle_frames,
            final_commands=self.applied.copy(),
            ngs=self.ngs_summary(),
        )


def run_loop(
    pm: PhysicalModel,
    products: LoopProducts,
    steps: int,
    *,
    settle_frames: int | None = None,
    science_every: int = 2,
    open_loop_every: int = 10,
    ngs_tip_tilt: bool = True,
    divergence_stroke_m: float = 1e-4,
    frozen: bool = False,
    on_frame: Callable[[int, np.ndarray], None] | None = None,
    lo_loop: bool = True,
    truth_loop: bool = True,
    lgs_slope_bias: np.ndarray | None = None,
    probe: Callable[[int], np.ndarray] | None = None,
    on_measurement: Callable[[int, np.ndarray], None] | None = None,
    lgs_disturbance: Callable[[int], np.ndarray | None] | None = None,
    geometric_bias: np.ndarray | None = None,
    modal_offset: np.ndarray | None = None,
    lo_patterns: Any = None,
    ref_patterns: Any = None,
    on_science: Callable[[int, float, np.ndarray], None] | None = None,
) -> LoopResult:
    """Run the closed loop for ``steps`` frames (module docstring).

    ``settle_frames`` defaults to the gain-ramp length plus ``steps // 4`` capped at half
    the run. Science metrics are sampled every ``science_every`` frames after settling
    and the open-loop reference every ``open_loop_every`` frames over the same window.
    ``frozen`` holds the atmosphere at ``t = 0`` (a static screen: the loop converges to
    the fitting, tomography and aliasing error alone, without temporal error).
    ``on_frame(k, commands)`` is called after each frame's update with the HO actuator
    commands ``M2C·m_k`` just computed (the LO loop's commands excluded; the Ref offset,
    which enters the HO residual, included).

    ``ngs_tip_tilt=False`` runs no LO correction at all; ``lo_loop`` selects the LO loop of
    the products when ``products.lo`` is set (else the legacy runner tip-tilt loop);
    ``truth_loop`` runs the Ref loop when ``products.truth`` is set; ``lgs_slope_bias``
    (rad, one value per LGS slope, config order) is added to every LGS frame of a
    non-inhibited WFS. A ``frozen`` run may exceed the screens' duration.

    ``probe(k)`` (actuator strokes [m], all DMs) is added to the DM commands during frame
    ``k`` without the controllers knowing (a calibration signal injected at the DMs, e.g.
    SPRINT's sinusoidal probes); ``on_measurement(k, s)`` receives each frame's LGS slopes
    (rad, config order) — the telemetry of such a run.

    ``lgs_disturbance(k)`` is called before frame ``k``'s LGS read: it may change the
    model's LGS state (e.g. each LGS's sodium altitude error) and returns ``None`` or a
    slope vector [rad, the LGS slopes] added to the frame of every non-inhibited LGS WFS
    (what the LGS alone see: uplink tip-tilt jitter; the science path does not).

    ``geometric_bias`` (rad, every WFS's slopes, config order) is added to the geometric
    slopes of every frame (static NCPA seen by the sensors, :mod:`~morfeo_calib.runner.
    ncpa_truth`); ``modal_offset`` (m, DM modes) is a static modal offset of the HO loop
    added to the Ref loop's (the NCPA preset from which the Ref integrator starts).

    ``lo_patterns`` / ``ref_patterns`` (``[(first HO frame, validity pattern), ...]``) force
    the LO / Ref loop's validity pattern for segments of the run (:mod:`~morfeo_calib.
    runner.lo_loop`); the result's ``field_tip_tilt_nm_series`` lets a segment's tip-tilt
    residual be judged on its own.

    ``on_science(k, t, commands)`` receives, at each science sample, the actuator strokes
    [m, all DMs] acting on the science path (what the residual is evaluated with): with
    the screens a function of time alone, two runs on one model differ in their science
    residual by exactly the DM shape of the difference of these commands.

    This is :class:`ClosedLoop` run to ``steps`` (its options grouped in
    :class:`LoopOptions`, :class:`Injections` and :class:`LoopHooks`).
    """
    options = LoopOptions(
        settle_frames=settle_frames,
        science_every=science_every,
        open_loop_every=open_loop_every,
        ngs_tip_tilt=ngs_tip_tilt,
        lo_loop=lo_loop,
        truth_loop=truth_loop,
        divergence_stroke_m=divergence_stroke_m,
        frozen=frozen,
        lo_patterns=lo_patterns,
        ref_patterns=ref_patterns,
    )
    injections = Injections(
        lgs_slope_bias=lgs_slope_bias,
        geometric_bias=geometric_bias,
        modal_offset=modal_offset,
        probe=probe,
        lgs_disturbance=lgs_disturbance,
    )
    hooks = LoopHooks(on_frame=on_frame, on_measurement=on_measurement, on_science=on_science)
    return ClosedLoop(pm, products, steps, options, injections, hooks).run()


def _mode_slices(products: LoopProducts) -> dict[str, slice]:
    out, start = {}, 0
    for name, m in products.m2c.items():
        out[name] = slice(start, start + m.shape[1])
        start += m.shape[1]
    return out


def _pattern_label(p: Pattern) -> str:
    return "".join("1" if v else "0" for v in p)
