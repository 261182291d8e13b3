"""Every LO validity pattern exercised in closed loop (issue 18, the gate's pattern run).

In normal operation a gate run meets only the patterns its sensors' frame rates make (on
mini ``110`` and ``111``: LOWFS3 delivers every second frame); the algebraic checks
verify each look-up-table matrix against the runner's own NGS interaction, but not the
loop it closes. The pattern run closes the products' loops once more on the same model
(same screens, the noise restarted, no LGS-only disturbances) and, after ``settle``
frames of the normal run, *forces* each non-empty LO pattern in turn for ``segment`` HO
frames (:meth:`~morfeo_calib.runner.ngs_sensors.NGSSensorBank.force`: the sensors a
pattern marks False are treated as lost, so the loop selects that pattern's matrix and
regroups its complementary filter). Each segment's tip-tilt residual is judged on its
own: the field RMS of the closed-loop tip-tilt over the segment's science samples, over
the run's open-loop tip-tilt (check ``lo_pattern_<pattern>_tip_tilt_ratio``, ≤
``max_lo_pattern_tip_tilt_ratio``: a pattern's loop must not leave more tip-tilt than no
correction at all). Correct mini products (60°/30°, seed 0): 0.24 – 0.79, the
single-NGS patterns highest (one NGS cannot sense the plate-scale modes); a
sign-flipped ``001`` matrix: 20 (diverged in its segment), patterns ``100``/``010``
swapped: 4.2 in the ``010`` segment.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.loop import LoopProducts, LoopResult, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel


def pattern_label(p) -> str:
    return "".join("1" if v else "0" for v in p)


def pattern_schedule(n_sensors: int, start: int, segment: int) -> list[tuple[int, tuple]]:
    """``[(first HO frame, pattern), ...]``: every non-empty pattern of ``n_sensors`` (all
    valid first), ``segment`` frames each from ``start`` on."""
    pats = [p for p in itertools.product((True, False), repeat=n_sensors) if any(p)]
    return [(start + i * segment, p) for i, p in enumerate(pats)]


def segment_tip_tilt_ratios(result: LoopResult, schedule, steps: int) -> dict[str, float]:
    """Per pattern: closed-loop field tip-tilt over its segment / the run's open-loop's."""
    if result.diverged:  # the run stopped: no pattern is judged good
        return {pattern_label(p): math.inf for _, p in schedule}
    frames = np.asarray(result.time_s) * result.rate_hz
    ol = result.field_mean(result.open_loop_tip_tilt_nm)
    tt = np.asarray(result.field_tip_tilt_nm_series)
    out = {}
    for i, (s0, p) in enumerate(schedule):
        s1 = schedule[i + 1][0] if i + 1 < len(schedule) else steps
        sel = (frames >= s0 - 1e-6) & (frames < s1 - 1e-6)
        v = float(np.sqrt(np.mean(tt[sel] ** 2))) if sel.any() else math.inf
        out[pattern_label(p)] = v / ol if ol > 0 else math.inf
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
    schedule = pattern_schedule(len(products.lo.sensors), settle, segment)
    steps = settle + segment * len(schedule)
    pm.reset_noise()
    pm.set_sodium_altitude_error(0.0)
    r = run_loop(pm, products, steps, settle_frames=settle, science_every=1,
                 lo_patterns=schedule, truth_loop=False)  # fmt: skip
    ratios = segment_tip_tilt_ratios(r, schedule, steps)
    checks = tuple(
        _check(f"lo_pattern_{lab}_tip_tilt_ratio", v, threshold, "<=")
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
