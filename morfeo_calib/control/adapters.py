"""The configuration's loops as transfer functions and analyses (the only place in
:mod:`morfeo_calib.control` that reads the configuration models).

:mod:`~morfeo_calib.control.transfer`, :mod:`~morfeo_calib.control.analysis` and
:mod:`~morfeo_calib.control.multivariable` are pure maths on arrays and transfer
functions; ``config.validators`` may import them without an import cycle.

The LO tip-tilt loop the runner closes is the ``loops.lo.controller`` filter *inside* the
multirate complementary filter whenever the LO WFSs run at different frame rates
(:mod:`morfeo_calib.runner.lo_loop`); its analysis is then that of
:func:`~morfeo_calib.control.transfer.complementary_equivalent` with
``loops.lo.tracking_gain``. With every LO WFS at one rate the filter alone runs.
"""

from __future__ import annotations

from morfeo_calib.config.models import Controller, IIRFilter, Integrator, Loop, Loops
from morfeo_calib.control.analysis import LoopAnalysis, analyze
from morfeo_calib.control.transfer import (
    TransferFunction,
    complementary_equivalent,
    iir,
    integrator,
)

#: Relative tolerance on two frame rates being the same.
RATE_TOL = 1e-9


def configured_loops(cfg) -> dict:
    """``{loop: (config loop, controller)}`` of the four loops the products close — the
    HO loop, the LO tip-tilt and focus controllers, the Ref (truth-sensing) loop — in the
    order and with the names of the ``temporal_filters`` product."""
    lo = cfg.loops.lo
    return {
        "ho": (cfg.loops.ho, cfg.loops.ho.controller),
        "lo_tip_tilt": (lo, lo.controller),
        "lo_focus": (lo, lo.focus_controller),
        "ref": (cfg.loops.ref, cfg.loops.ref.controller),
    }


def from_controller(controller: Controller) -> TransferFunction:
    """The transfer function of a configured controller (``Integrator`` or ``IIRFilter``)."""
    if isinstance(controller, Integrator):
        return integrator(controller.gain, controller.leak)
    if isinstance(controller, IIRFilter):
        return iir(controller.gain, controller.zeros, controller.poles)
    raise TypeError(f"unknown controller type {type(controller).__name__}")


def distinct_rates(rates_hz) -> int:
    """How many distinct frame rates (relative tolerance ``RATE_TOL``)."""
    out: list[float] = []
    for r in sorted(float(x) for x in rates_hz):
        if not out or abs(r - out[-1]) > RATE_TOL * r:
            out.append(r)
    return len(out)


def lo_multirate(cfg) -> bool:
    """True when the LO WFSs of ``cfg`` run at different rates (complementary filter on)."""
    return distinct_rates(w.frame_rate_hz for w in cfg.wfs if w.kind == "lo") > 1


def lo_tip_tilt_transfer(lo_fast: TransferFunction, tracking_gain: float, multirate: bool):
    """The LO tip-tilt controller the runner closes (module docstring)."""
    return complementary_equivalent(lo_fast, tracking_gain) if multirate else lo_fast


def analyze_loop(loop: Loop, controller: Controller | None = None) -> LoopAnalysis:
    """:func:`~morfeo_calib.control.analysis.analyze` for a configured loop (its
    ``controller`` unless one is given), the controller alone."""
    c = loop.controller if controller is None else controller
    return analyze(from_controller(c), loop.delay_frames, loop.rate_hz)


def loop_transfers(loops: Loops, *, lo_multirate: bool = False) -> dict:
    """``{name: (controller TF, delay [frames], rate [Hz])}`` of the four loops the runner
    closes: ``ho``, ``lo_tip_tilt`` (with the complementary filter when ``lo_multirate``),
    ``lo_focus`` and ``ref``."""
    lo = loops.lo
    tt = lo_tip_tilt_transfer(from_controller(lo.controller), lo.tracking_gain, lo_multirate)
    return {
        "ho": (from_controller(loops.ho.controller), loops.ho.delay_frames, loops.ho.rate_hz),
        "lo_tip_tilt": (tt, lo.delay_frames, lo.rate_hz),
        "lo_focus": (from_controller(lo.focus_controller), lo.delay_frames, lo.rate_hz),
        "ref": (from_controller(loops.ref.controller), loops.ref.delay_frames, loops.ref.rate_hz),
    }


def analyze_loops(
    loops: Loops, *, lo_multirate: bool = False, s_max: float | None = None
) -> dict[str, LoopAnalysis]:
    """The scalar analysis of the four loops of :func:`loop_transfers`."""
    kw = {} if s_max is None else {"s_max": s_max}
    return {
        name: analyze(tf, d, rate, **kw)
        for name, (tf, d, rate) in loop_transfers(loops, lo_multirate=lo_multirate).items()
    }


def analyze_config(cfg) -> dict[str, LoopAnalysis]:
    """:func:`analyze_loops` of ``cfg`` as the runner closes it (LO multirate from its WFS
    rates, the gate's ‖S‖∞ limit)."""
    return analyze_loops(
        cfg.loops, lo_multirate=lo_multirate(cfg), s_max=cfg.validation.max_sensitivity_peak
    )
