"""Every LO validity pattern exercised in closed loop (issue 18, the gate's pattern run).

In normal operation a gate run meets only the patterns its sensors' frame rates make (on
mini ``110`` and ``111``: LOWFS3 delivers every second frame); the algebraic checks
verify each look-up-table matrix against the runner's own NGS interaction, but not the
loop it closes. The pattern run closes the products' loops once more on the same model
(same screens, the noise restarted, no LGS-only disturbances) and, after ``settle``
frames of the normal run, *forces* each non-empty LO pattern in turn for ``segment`` HO
frames (:meth:`~morfeo_calib.runner.ngs_sensors.NGSSensorBank.force`: the sensors a
pattern marks False are treated as lost, so the loop selects that pattern's matrix and
regroups its complementary filter). Each segment is judged on its own, by the runner's
truth: the tip-tilt that the pattern's fast sensors see in closed loop (their geometric
slopes, DM included; the last two thirds of the segment) over what they would see
uncorrected on the same frames (check ``lo_pattern_<pattern>_tip_tilt_ratio``, ≤
``max_lo_pattern_tip_tilt_ratio`` = 2: a pattern's loop must not leave its own sensors
with twice the tip-tilt of no correction at all — a loop of the wrong sign or gain
diverges). The figure is noisy — 20 frames of one or two sensors' tip-tilt, against a
residual set by the switch (the LO modes re-estimated from fewer sensors) and the NGS
noise: correct mini products reach 0.04 – 4.5 over 24 runs (seeds 0 – 5 at 30°, 45°,
60°, 85°; bench/results/gate_margins.json), 3 above 2 — so the run is opt-in
(``validation.lo_pattern_segment_frames``, default 0) and the gate's verdict on each
pattern's matrix is the algebraic ``lo_lut_<pattern>`` check. A sign-flipped ``001``
matrix: 6.4 in its segment (30°, seed 1), or divergence (every pattern then fails); the
``100`` and ``010`` matrices swapped: 0.60 and 0.80, not rejected here (the other
sensor's matrix reads zeros: no correction, the command held).
(The science-field tip-tilt of a segment is no criterion: one NGS cannot sense the
plate-scale modes, and 60 ms of field tip-tilt fluctuate too much against the run's mean.)
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.coverage import ho_keys, lo_keys
from morfeo_calib.runner.loop import LoopProducts, run_loop
from morfeo_calib.runner.ngs_sensors import PatternSchedule
from morfeo_calib.runner.physical_model import PhysicalModel


def pattern_label(p) -> str:
    return "".join("1" if v else "0" for v in p)


def pattern_schedule(n_sensors: int, start: int, segment: int) -> list[tuple[int, tuple]]:
    """``[(first HO frame, pattern), ...]``: every non-empty pattern of ``n_sensors`` (all
    valid first), ``segment`` frames each from ``start`` on."""
    pats = [p for p in itertools.product((True, False), repeat=n_sensors) if any(p)]
    return [(start + i * segment, p) for i, p in enumerate(pats)]


def sensor_tip_tilt(pm: PhysicalModel, names, slopes: np.ndarray) -> np.ndarray:
    """(n_frames, n_sensors) squared tip-tilt [rad²] of each sensor: the mean x and mean y
    of its (geometric) slopes, stacked in ``names`` order (x slopes, then y, per sensor)."""
    out, a = [], 0
    for n in names:
        k = pm.slope_slices[n].stop - pm.slope_slices[n].start
        blk = slopes[:, a : a + k]
        h = k // 2
        out.append(np.mean(blk[:, :h], axis=1) ** 2 + np.mean(blk[:, h:], axis=1) ** 2)
        a += k
    return np.column_stack(out)


def fast_sensors(pm: PhysicalModel, names, pattern) -> np.ndarray:
    """The pattern's *fast* sensors (its valid sensors of the highest frame rate): those
    whose tip-tilt the LO loop corrects at its full bandwidth; a slower sensor sets the
    complementary filter's DC offset, with the tracking time constant (0.1 s by default),
    longer than a segment."""
    v = np.asarray(pattern, dtype=bool)
    rate = np.array([pm.wfs_by_name(n).config.frame_rate_hz for n in names], dtype=float)
    return v & (rate >= rate[v].max() * (1 - 1e-9))


def segment_ratios(pm, names, schedule: PatternSchedule, rate_hz: float, steps: int) -> dict:
    """Per forced pattern: the RMS tip-tilt its fast sensors (:func:`fast_sensors`) see in
    closed loop over its segment, the first third left out (the switch's transient: new
    matrix, regrouped filter), from the runner's geometric slopes (DM included), over what
    they see without correction on the same frames."""
    frames = np.asarray(schedule.frames)
    closed = sensor_tip_tilt(pm, names, np.asarray(schedule.slopes))
    rows = np.concatenate([np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop)
                           for n in names])  # fmt: skip
    segs = schedule.segments
    first = segs[0][0]
    keep = frames >= first
    opened = np.zeros_like(closed)
    for j in np.flatnonzero(keep):
        opened[j] = sensor_tip_tilt(
            pm, names, pm.geometric_slopes(frames[j] / rate_hz)[rows][None]
        )[0]
    out = {}
    for i, (s0, p) in enumerate(segs):
        s1 = segs[i + 1][0] if i + 1 < len(segs) else steps
        sel = (frames >= s0 + (s1 - s0) // 3) & (frames < s1)
        v = fast_sensors(pm, names, p)
        num, den = float(closed[sel][:, v].sum()), float(opened[sel][:, v].sum())
        out[pattern_label(p)] = math.sqrt(num / den) if sel.any() and den > 0 else math.inf
    return out


def lo_pattern_checks(
    pm: PhysicalModel,
    products: LoopProducts,
    *,
    settle: int,
    segment: int,
    threshold: float,
) -> tuple[tuple[GateCheck, ...], dict]:
    """The pattern run (module docstring) on ``pm``: its checks and its figures."""
    if products.lo is None:
        return (), {}
    names = list(products.lo.sensors)
    schedule = PatternSchedule(pattern_schedule(len(names), settle, segment), record=True)
    steps = settle + segment * len(schedule.segments)
    pm.reset_noise()
    pm.set_sodium_altitude_error(0.0)
    r = run_loop(pm, products, steps, settle_frames=settle, lo_patterns=schedule,
                 truth_loop=False)  # fmt: skip
    if r.diverged:  # the run stopped: no pattern is judged good
        ratios = {pattern_label(p): math.inf for _, p in schedule.segments}
    else:
        ratios = segment_ratios(pm, names, schedule, r.rate_hz, steps)
    checks = tuple(
        _check(f"lo_pattern_{lab}_tip_tilt_ratio", v, threshold, "<=",
               products=ho_keys(products.keys) + lo_keys(products.keys, [lab]))
        for lab, v in ratios.items()
    )  # fmt: skip
    figures = {
        "steps": steps,
        "segment_frames": segment,
        "tip_tilt_ratio": ratios,
        "cycles": r.ngs.get("lo_patterns", {}),
        "diverged": r.diverged,
    }
    return checks, figures
