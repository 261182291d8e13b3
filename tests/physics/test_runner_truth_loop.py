"""The runner's Ref (truth-sensing) loop from the products (runner/truth_loop.py): an
LGS-path astigmatism (a static bias in every LGS frame, as NCPA or sodium-profile
centroid biases give) is put on the science path by the HO loop and removed from it by
the Ref loop, with the time constant of its integrator; at its nominal gain the Ref loop
leaves the HO loop's performance unchanged.

Noise is off so that two runs that differ only by the bias differ by the closed loops'
(linear) response to that bias alone."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from morfeo_calib.runner.loop import run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

AMP_M = 50e-9  # Z5 (astigmatism 45°) of the LGS-path aberration, m RMS
SPEEDUP = 50  # the Ref gain ×50 (6e-4 → 0.03 at 100 Hz): τ 16.7 s → 0.33 s


def _z5(cfg, x, y):
    r = 0.5 * cfg.telescope.diameter_m
    return math.sqrt(6) * 2 * x * y / r**2


def _lgs_bias(pm):
    """LGS slopes [rad] of the pupil-plane OPD AMP_M·Z5, seen by every LGS WFS."""
    lgs = [s for s in pm.wfs if s.kind == "lgs"]
    return np.concatenate(
        [s.sampling.slopes(AMP_M * _z5(pm.cfg, s.sampling.x, s.sampling.y)) for s in lgs]
    )


def _science_z5_nm(pm, commands):
    """Z5 [nm RMS] of the DM OPD of ``commands`` in every science direction."""
    p = pm.science_pupil
    d = pm.science_opd(0.0, commands) - pm.science_opd(0.0, None)
    basis = np.column_stack([np.ones_like(p.x), p.x, p.y, _z5(pm.cfg, p.x, p.y)])
    return np.linalg.lstsq(basis, d.T, rcond=None)[0][3] / 1e-9


def _model(cfg, steps):
    return PhysicalModel(cfg, seed=0, options=RunnerOptions(duration_s=steps / 500, noise=False))


def test_ref_loop_removes_an_lgs_path_astigmatism(mini_cfg, ngs_loop_products):
    steps, every = 600, 50
    truth = ngs_loop_products.truth
    spec = truth.controller
    fast = dataclasses.replace(spec, num=spec.num * SPEEDUP, gain_ramp=np.linspace(0, 1, 11))
    products = dataclasses.replace(
        ngs_loop_products, truth=dataclasses.replace(truth, controller=fast)
    )
    tau_s = 1.0 / (float(fast.num[0]) * fast.rate_hz)
    assert tau_s == pytest.approx(truth.time_constant_s / SPEEDUP)
    runs = {}
    for on in (True, False):
        for biased in (True, False):
            pm = _model(mini_cfg, steps)
            series = {}

            def on_frame(k, c, series=series):
                if (k + 1) % every == 0:
                    series[k + 1] = c.copy()

            r = run_loop(
                pm,
                products,
                steps,
                frozen=True,
                truth_loop=on,
                lgs_slope_bias=_lgs_bias(pm) if biased else None,
                on_frame=on_frame,
            )
            assert not r.diverged and r.ngs["truth_loop"] is on
            runs[on, biased] = (r, series, pm)
    field = runs[True, True][0].in_field
    z5 = {}
    for on in (True, False):
        (rb, sb, pm), (rn, sn, _) = runs[on, True], runs[on, False]
        z5[on] = _science_z5_nm(pm, rb.final_commands - rn.final_commands)[field]
        series = {k: np.mean(_science_z5_nm(pm, sb[k] - sn[k])[field]) for k in sb}
        z5[on, "series"] = series
    # Without the Ref loop the HO loop nulls the LGS frames: the science path gets -AMP.
    # Measured: field -49.1 … -46.9 nm.
    assert np.all(np.abs(z5[False] + AMP_M / 1e-9) < 0.1 * AMP_M / 1e-9), z5[False]
    # With it, after 600 frames (3.6 τ of the sped-up loop): measured field mean -1.4 nm
    # (-3.4 … +0.4 nm over the field) with the Ref modes selected cluster-wise (greedy mode
    # by mode, which split degenerate KL pairs: -8.2 … +0.05 nm).
    assert np.max(np.abs(z5[True])) < 0.12 * AMP_M / 1e-9, z5[True]
    # Decay of the science astigmatism, frames 100 → 400 (after the 10-cycle ramp):
    # exponential with τ ≈ 1/(g f): measured 0.36 s for 0.33 s (the 2-cycle delay).
    s = z5[True, "series"]
    tau_fit = (400 - 100) / 500.0 / math.log(s[100] / s[400])
    assert 0.8 * tau_s < tau_fit < 1.6 * tau_s, (tau_fit, tau_s)


def test_nominal_ref_loop_does_not_disturb_the_ho_loop(mini_cfg, ngs_loop_products):
    truth = ngs_loop_products.truth
    # 6e-4 per Ref frame at 100 Hz: τ = 16.7 s, bandwidth g f / 2π ≈ 0.0095 Hz.
    assert truth.time_constant_s == pytest.approx(1 / (6e-4 * 100.0))
    steps = 400
    ratio = {}
    for on in (True, False):
        r = run_loop(_model(mini_cfg, steps), ngs_loop_products, steps, truth_loop=on)
        ratio[on] = r.field_mean(r.wfe_tt_removed_nm) / r.field_mean(r.open_loop_wfe_tt_removed_nm)
        if on:
            # 80 Ref cycles: REFWFS1 fresh in each, REFWFS2 (83.3 Hz) in 66, REFWFS3 in 33.
            assert r.ngs["ref_patterns"] == {"100": 14, "110": 33, "111": 33}
    # Measured: 0.4187 with, 0.4188 without (seed 0).
    assert abs(ratio[True] - ratio[False]) < 0.01 * ratio[False], ratio
