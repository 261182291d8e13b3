"""The Ref loop's sign and gain seen in closed loop, accelerated (issue 18, the gate).

The Ref (truth-sensing) loop removes what the LGS see and the science does not (NCPA,
sodium-profile centroid biases) with a time constant of ``1/(g f)`` — 16.7 s for the
seed's 6e-4 at 100 Hz, two orders of magnitude longer than a gate run. The algebraic
checks verify each Ref look-up-table matrix against the runner's own NGS interaction
(``ref_lut_<pattern>_gain`` / ``_sign``); this check closes the whole chain instead:

* **Disturbance (the runner's, no product in it)**: a static LGS-path aberration, the
  pupil-plane OPD ``A·Z5`` (astigmatism, :data:`AMPLITUDE_M` m RMS over the pupil) added
  to every LGS frame as the slopes the runner's own SH model gives for it. The HO loop
  puts it on the science path (``−A·Z5``, as the telescope would); the Ref loop, seeing
  it in the NGS directions, must take it off.
* **Acceleration (documented)**: the products' Ref filter with its numerator scaled so
  that its gain per Ref cycle is :data:`GAIN_PER_CYCLE` (``K = GAIN_PER_CYCLE / g`` with
  ``g`` the *configured* gain; τ = 1/GAIN_PER_CYCLE Ref cycles, 0.33 s on mini) and no
  gain ramp; the configured rate and delay. Everything else — the products' Ref
  matrices, ``Π P E``, the HO and LO loops, the runner's sensors, turbulence and noise —
  as in the gate's run.
* **Measurement, exact**: the loops are linear, so four runs on the same screens and
  noise draws (Ref loop on/off × disturbance on/off) give the closed loops' response to
  the disturbance alone: ``z_on``, ``z_off`` the science-path Z5 [m RMS, mean over the
  science directions] of the DM commands' difference after :data:`CYCLES` Ref cycles.
  ``q = z_on / z_off`` is the fraction the Ref loop left. Since only differences enter,
  the four runs hold the gate's screens frozen at ``t = 0`` (the turbulence cancels
  whatever its evolution: on mini the figures equal those of evolving screens to 5e-15,
  at a quarter of the cost) and read one science sample each.
* **Expected**: the same accelerated integrator (the configuration's controller, delay
  and cycle) on a unit plant, ``q_exp`` after as many cycles (the HO loop's own lag, a
  few HO frames, is not modelled: it changes ``ln q`` by a few per cent).

Check ``ref_step_gain_ratio`` = ``ln|q| / ln q_exp``, the effective loop gain over the
configured one, must lie in [:data:`MIN_GAIN_RATIO`, :data:`MAX_GAIN_RATIO`]: a loop of
the wrong sign grows (``|q| > 1``: a negative ratio), one ten times too weak leaves
``|q| ≈ q_exp^0.1`` (0.1), one three times too strong 3; a Ref reconstructor that reads
Z5 as another mode leaves it (≈ 0). Reported as one check on ``|log₂ ratio|`` (≤ 1, i.e.
within a factor of two), ``inf`` when the sign is wrong.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from morfeo_calib.control.adapters import from_controller
from morfeo_calib.control.filters import DelayLine
from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.coverage import truth_keys, used_patterns
from morfeo_calib.runner.loop import LoopProducts, run_loop
from morfeo_calib.runner.masked_controller import MaskedController
from morfeo_calib.runner.ngs_sensors import cycle_period
from morfeo_calib.runner.physical_model import PhysicalModel

#: Z5 amplitude of the LGS-path aberration [m RMS over the pupil].
AMPLITUDE_M = 50e-9
#: Accelerated Ref gain per Ref cycle (τ = 1/GAIN_PER_CYCLE cycles).
GAIN_PER_CYCLE = 0.03
#: Ref cycles per run (2 τ: q_exp ≈ e⁻²).
CYCLES = 67
MAX_GAIN_RATIO = 2.0
#: Largest extra lag of the fitted model [Ref cycles].
MAX_EXTRA_LAG = 4
#: Cycles left out of the fit (the HO loop's own settling on the disturbance).
FIRST_FITTED_CYCLE = 10
#: A trajectory further than this (RMS of ``q``) from every integrator's is no integrator
#: of the right sign at all (check value ``inf``).
MAX_FIT_RMS = 0.1


def z5(cfg, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Noll Z5 (astigmatism at 45°), unit RMS over the telescope pupil, at ``x, y`` [m]."""
    r = 0.5 * cfg.telescope.diameter_m
    return math.sqrt(6.0) * 2.0 * x * y / r**2


def lgs_bias(pm: PhysicalModel, amplitude_m: float = AMPLITUDE_M) -> np.ndarray:
    """LGS slopes [rad] of the pupil-plane OPD ``amplitude_m · Z5`` (config order)."""
    lgs = [s for s in pm.wfs if s.kind == "lgs"]
    return np.concatenate(
        [s.sampling.slopes(amplitude_m * z5(pm.cfg, s.sampling.x, s.sampling.y)) for s in lgs]
    )


def science_z5_projector(pm: PhysicalModel) -> np.ndarray:
    """The row of the least-squares fit of piston, tip, tilt and Z5 on the science pupil's
    samples that gives the Z5 coefficient [m RMS per m of OPD]."""
    p = pm.science_pupil
    basis = np.column_stack([np.ones_like(p.x), p.x, p.y, z5(pm.cfg, p.x, p.y)])
    return np.linalg.pinv(basis)[3]


def science_z5(pm: PhysicalModel, commands: np.ndarray, row: np.ndarray | None = None) -> float:
    """Z5 [m RMS] of the DM OPD of ``commands``, mean over the science directions
    (``row``: :func:`science_z5_projector`, computed when not given)."""
    row = science_z5_projector(pm) if row is None else row
    return float(np.mean(pm.dm_science_opd(commands) @ row))


def expected_remaining(
    cfg, cycles: int, gain_per_cycle: float = GAIN_PER_CYCLE, extra_delay: int = 0
) -> np.ndarray:
    """``q_exp`` after each of ``cycles`` Ref cycles: the unit step the accelerated
    configured Ref controller leaves on a unit plant with the configured delay plus
    ``extra_delay`` [Ref frames] (entry ``k − 1`` after ``k`` cycles)."""
    return expected_remaining_many(cfg, cycles, np.array([gain_per_cycle]), extra_delay)[:, 0]


def expected_remaining_many(
    cfg, cycles: int, gains_per_cycle: np.ndarray, extra_delay: int = 0
) -> np.ndarray:
    """:func:`expected_remaining` for several gains per cycle at once, ``(cycles, n)``:
    one channel per gain. The controller is linear, so a numerator scaled by ``k`` is the
    unscaled controller fed ``k`` times the error."""
    loop = cfg.loops.ref
    tf = from_controller(loop.controller)
    k = np.asarray(gains_per_cycle, dtype=float).ravel() / float(loop.controller.gain)
    ctl = MaskedController(np.asarray(tf.num), np.asarray(tf.den), k.size)
    delay = DelayLine(float(loop.delay_frames) + extra_delay, k.size)
    every = np.ones(k.size, dtype=bool)
    applied = np.zeros(k.size)
    out = np.empty((cycles, k.size))
    for i in range(cycles):
        err = 1.0 - applied  # the unit step minus the applied correction
        applied = delay.push(ctl.step(k * err, every))
        out[i] = 1.0 - applied
    return out


def fitted_gain_ratio(cfg, q: np.ndarray, first: int) -> tuple[float, float]:
    """The gain ratio ``ρ`` (over the configured gain) whose expected trajectory
    :func:`expected_remaining` (gain ``ρ·GAIN_PER_CYCLE``) fits the measured ``q`` (entry
    ``k − 1`` after ``k`` cycles) best from cycle ``first`` on, by least squares over
    ``log₂ ρ`` in [−4, 4] (steps of 1/16) and an extra lag of 0 – :data:`MAX_EXTRA_LAG`
    Ref cycles (the HO loop's response to the offset and the Ref WFS's integration over
    its cycle, which the unit plant leaves out; not judged), and the fit's RMS residual.
    Ties go to the smallest lag, then the smallest gain."""
    best = (math.inf, math.nan)
    sel = slice(first, q.size)
    ratios = 2.0 ** (np.arange(-64, 65) / 16.0)
    for lag in range(MAX_EXTRA_LAG + 1):
        e = expected_remaining_many(cfg, q.size, GAIN_PER_CYCLE * ratios, lag)
        rms = np.sqrt(np.mean((q[sel, None] - e[sel]) ** 2, axis=0))
        i = int(np.argmin(rms))
        if rms[i] < best[0]:
            best = (float(rms[i]), float(ratios[i]))
    return best[1], best[0]


def accelerated(products: LoopProducts, cfg, gain_per_cycle: float = GAIN_PER_CYCLE):
    """``products`` with the Ref filter's numerator scaled to ``gain_per_cycle`` of the
    *configured* gain and no gain ramp (module docstring)."""
    tr = products.truth
    assert tr is not None
    spec = tr.controller
    k = gain_per_cycle / float(cfg.loops.ref.controller.gain)
    fast = replace(spec, num=np.asarray(spec.num) * k, gain_ramp=np.ones(1))
    return replace(products, truth=replace(tr, controller=fast))


def _z5_series(pm: PhysicalModel, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    row = science_z5_projector(pm)
    return np.array([science_z5(pm, x - y, row) for x, y in zip(a, b, strict=True)])


def ref_step_checks(
    cfg, pm: PhysicalModel, products: LoopProducts
) -> tuple[tuple[GateCheck, ...], dict]:
    """Four runs on ``pm`` (module docstring): the check and its figures."""
    if products.truth is None:
        return (), {}
    fast = accelerated(products, cfg)
    cycle = cycle_period(float(cfg.loops.ref.rate_hz), float(cfg.loops.ho.rate_hz))
    steps = CYCLES * cycle
    bias = lgs_bias(pm)
    runs: dict[tuple[bool, bool], np.ndarray] = {}
    diverged = False
    patterns: set[str] = set()  # the Ref patterns the runs applied
    for on in (True, False):
        for biased in (True, False):
            pm.reset_noise()
            pm.set_sodium_altitude_error(0.0)
            out: list[np.ndarray] = []

            def keep(k, c, out=out):
                if (k + 1) % cycle == 0:  # the end of each Ref cycle
                    out.append(c.copy())

            r = run_loop(pm, fast, steps, settle_frames=steps // 2, truth_loop=on,
                         science_every=steps, open_loop_every=steps, frozen=True,
                         lgs_slope_bias=bias if biased else None, on_frame=keep)  # fmt: skip
            diverged |= r.diverged or len(out) != CYCLES
            patterns |= set(used_patterns(r.ngs, "ref"))
            runs[on, biased] = np.array(out) if len(out) == CYCLES else np.zeros((CYCLES, 1))
    if diverged:
        ratio, rms, q = math.nan, math.inf, np.full(CYCLES, math.inf)
        z_off = math.nan
    else:
        z_on = _z5_series(pm, runs[True, True], runs[True, False])
        z_off_k = _z5_series(pm, runs[False, True], runs[False, False])
        z_off = float(z_off_k[-1])
        q = np.divide(z_on, z_off_k, out=np.full(CYCLES, math.inf), where=z_off_k != 0)
        ratio, rms = fitted_gain_ratio(cfg, q, FIRST_FITTED_CYCLE)
    error = abs(math.log2(ratio)) if rms <= MAX_FIT_RMS else math.inf
    read = truth_keys(products.keys, sorted(patterns))  # the Ref loop's products
    checks = (_check("ref_step_gain_error", error, math.log2(MAX_GAIN_RATIO), "<=",
                     products=read),)  # fmt: skip
    q_exp = expected_remaining(cfg, CYCLES)
    figures = {
        "z5_amplitude_nm": AMPLITUDE_M * 1e9,
        "gain_per_cycle": GAIN_PER_CYCLE,
        "cycles": CYCLES,
        "ho_frames": steps,
        "science_z5_ho_only_nm": z_off * 1e9,
        "remaining": [float(x) for x in q],
        "remaining_expected": [float(x) for x in q_exp],
        "gain_ratio": ratio,
        "fit_rms": rms,
        "diverged": diverged,
    }
    return checks, figures
