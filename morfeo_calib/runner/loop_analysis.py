"""The loop analysis of what the products close, and the gate's checks of it.

For a set of loop products (:class:`~morfeo_calib.runner.loop.LoopProducts`) and the
configuration that runs them:

* ``ho``: the multivariable analysis (:mod:`morfeo_calib.control.multivariable`) of the
  loop matrix of the configured law — ``Mc D_DM`` (integrator) or ``Mc D_DM + H`` (POLC,
  the identity for consistent products) — with the ``temporal_filters`` HO controller and
  delay;
* ``lo_tip_tilt``: the ``lo_tip_tilt`` filter, inside the multirate complementary filter
  (its LTI equivalent, :func:`~morfeo_calib.control.transfer.complementary_equivalent`,
  with the products' g_track) when the LO WFSs run at different rates, as the runner
  closes it (:mod:`morfeo_calib.runner.lo_loop`);
* ``lo_focus`` and ``ref``: their filters. The products hold no LO/Ref interaction matrix
  to form those loop matrices: their loop gain is 1 per mode (the reconstructors invert
  the runner's responses by construction), so the per-mode figures are the scalar ones.

:func:`loop_analysis_checks` turns it into gate checks: for each loop, the worst mode's
‖S‖∞ against ``validation.max_sensitivity_peak`` and the number of unstable modes
against 0.
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.control.adapters import lo_multirate, lo_tip_tilt_transfer
from morfeo_calib.control.multivariable import (
    ModalLoopAnalysis,
    analyze_loop_matrix,
    analyze_modes,
    loop_matrix,
)
from morfeo_calib.control.transfer import TransferFunction
from morfeo_calib.runner.checks import check as _check


def _tf(spec) -> TransferFunction:
    return TransferFunction(np.asarray(spec.num, float), np.asarray(spec.den, float))


def analyze_products(cfg, products) -> dict[str, ModalLoopAnalysis]:
    """``{loop: ModalLoopAnalysis}`` of the loops these products close (module docstring)."""
    s_max = float(cfg.validation.max_sensitivity_peak)
    out: dict[str, ModalLoopAnalysis] = {}
    ho = products.ho
    if products.d_dm is not None:
        m = loop_matrix(products.law, products.mc, products.d_dm, products.h)
        out["ho"] = analyze_loop_matrix(_tf(ho), ho.delay_frames, m, s_max=s_max)
    lo = products.lo
    if lo is not None:
        tt = lo_tip_tilt_transfer(_tf(lo.tip_tilt), lo.tracking_gain, lo_multirate(cfg))
        out["lo_tip_tilt"] = analyze_modes(tt, lo.tip_tilt.delay_frames, np.ones(2), s_max=s_max)
        n_focus = max(lo.n_modes - 2, 1)
        out["lo_focus"] = analyze_modes(
            _tf(lo.focus), lo.focus.delay_frames, np.ones(n_focus), s_max=s_max
        )
    elif products.lo_tip_tilt is not None:
        spec = products.lo_tip_tilt
        out["lo_tip_tilt"] = analyze_modes(_tf(spec), spec.delay_frames, np.ones(2), s_max=s_max)
    if products.truth is not None:
        spec = products.truth.controller
        n_ref = products.truth.to_dm.shape[1]
        out["ref"] = analyze_modes(_tf(spec), spec.delay_frames, np.ones(n_ref), s_max=s_max)
    return out


def loop_analysis_checks(cfg, products) -> tuple:
    """The gate's checks of :func:`analyze_products` (module docstring); each lists the
    products its loop matrix and filter came from (``temporal_filters``, and for the HO
    loop the command and POLC matrices)."""
    limit = float(cfg.validation.max_sensitivity_peak)
    k = products.keys.get
    checks = []
    for name, a in analyze_products(cfg, products).items():
        read = [k("temporal_filters")]
        if name == "ho":
            read += [k("command_matrix"), k("polc")]
        checks.append(_check(f"{name}_worst_mode_sensitivity_peak", a.worst_sensitivity_peak,
                             limit, "<=", products=read))  # fmt: skip
        checks.append(_check(f"{name}_unstable_modes", a.n_unstable, 0, "<=", "mode",
                             products=read))  # fmt: skip
    return tuple(checks)
