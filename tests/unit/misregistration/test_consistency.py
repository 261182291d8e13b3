"""Cross-pair consistency: the systematic floor, the WFS pupils held by default, and the
naming of a label that does not fit (synthetic pairs through the forward model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.misregistration import consistency
from morfeo_calib.misregistration.combine import WFSPupil, combine_pairs
from morfeo_calib.misregistration.metric import dm_frame
from morfeo_calib.misregistration.parameters import with_vector
from morfeo_calib.optics.misregistration import Misregistration
from tests.unit.misregistration.test_combine import SD, ZENITH, P, _pair, _synth


def _dms(cfg, rng):
    return {
        d.name: Misregistration(rng.normal(0, 0.05), rng.normal(0, 0.05), rng.normal(0, 2e-3))
        for d in cfg.dms
    }


def _lgs(cfg):
    return {w.name: WFSPupil() for w in cfg.wfs if w.kind == "lgs"}


def _check(cfg, pairs):
    s = cfg.misregistration
    used = consistency.floored(cfg, pairs, s.pair_floor_pitch)
    comb = combine_pairs(cfg, used, ZENITH, estimate_wfs=s.estimate_wfs_pupils)
    return comb, consistency.check(
        cfg, used, comb, ZENITH, k_sigma=s.max_chi2_sigma, estimate_wfs=s.estimate_wfs_pupils
    )


def test_floor_is_the_configured_displacement(mini_cfg):
    f = consistency.floor_std(mini_cfg, "M4", P, 0.01)
    frame = dm_frame(mini_cfg, "M4")
    base = Misregistration()
    for name, sd in zip(P, f, strict=True):
        step = np.array([sd if n == name else 0.0 for n in P])
        assert frame.displacement_pitch(with_vector(base, P, step), base) == pytest.approx(
            0.01, rel=1e-5
        )


def test_wfs_pupils_held_by_default_give_the_inverse_variance_mean(mini_cfg):
    """Default: the WFS pupil terms are not fitted; the M4 rotation σ is that of the
    inverse-variance mean of its pairs (here 6 equal pairs: σ/√6), far below what the
    fit with per-WFS pupil terms gives."""
    assert mini_cfg.misregistration.estimate_wfs_pupils is False
    rng = np.random.default_rng(3)
    pairs = _synth(mini_cfg, _dms(mini_cfg, rng), _lgs(mini_cfg), rng)
    used = consistency.floored(mini_cfg, pairs, mini_cfg.misregistration.pair_floor_pitch)
    held = combine_pairs(mini_cfg, used, ZENITH, estimate_wfs=False)
    fitted = combine_pairs(mini_cfg, used, ZENITH, estimate_wfs=True)
    assert held.wfs_estimated == () and len(fitted.wfs_estimated) == 6
    own = [p for p in used if p.dm == "M4"]
    ivm = 1.0 / math.sqrt(sum(1.0 / p.covariance[2, 2] for p in own))
    assert held.dm_std("M4")[2] == pytest.approx(ivm, rel=1e-6)
    assert fitted.dm_std("M4")[2] > 3 * ivm


def test_consistent_pairs_are_not_refused(mini_cfg):
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        _, reasons = _check(mini_cfg, _synth(mini_cfg, _dms(mini_cfg, rng), _lgs(mini_cfg), rng))
        assert reasons == [], (seed, reasons)


def test_a_wfs_whose_footprints_are_elsewhere_is_named(mini_cfg):
    """LGSWFS4's pairs computed as if LGSWFS1 had seen them: each DM shifted by
    (θ4 − θ1)·h, growing with the DM's altitude."""
    rng = np.random.default_rng(7)
    dms = _dms(mini_cfg, rng)
    pairs = _synth(mini_cfg, dms, _lgs(mini_cfg), rng)
    src = {w.name: derived.wfs_source(mini_cfg, w, ZENITH) for w in mini_cfg.wfs}
    d_theta = np.array(
        [src["LGSWFS4"].theta_x - src["LGSWFS1"].theta_x,
         src["LGSWFS4"].theta_y - src["LGSWFS1"].theta_y]
    )  # fmt: skip
    h = {d.name: d.conjugation_m for d in mini_cfg.dms}
    out = []
    for p in pairs:
        if p.wfs == "LGSWFS1":
            v = p.values.copy()
            v[:2] += d_theta * h[p.dm] * 0.1  # a tenth of it: 3 σ on M4, 30 σ on DM1
            p = _pair(p.wfs, p.dm, with_vector(p.misregistration, P, v), p.covariance)
        out.append(p)
    _, reasons = _check(mini_cfg, out)
    (reason,) = reasons
    assert "WFS LGSWFS1 does not fit the others" in reason, reason


def test_a_cone_scale_that_does_not_fit_names_the_dm_and_the_elevation(mini_cfg):
    """DM1's pairs shifted by −μ θ_w h (μ = 3 %): the cone of another zenith angle."""
    rng = np.random.default_rng(8)
    pairs = _synth(mini_cfg, _dms(mini_cfg, rng), _lgs(mini_cfg), rng, sd=SD)
    src = {w.name: derived.wfs_source(mini_cfg, w, ZENITH) for w in mini_cfg.wfs}
    h = next(d.conjugation_m for d in mini_cfg.dms if d.name == "DM1")
    out = []
    for p in pairs:
        if p.dm == "DM1":
            v = p.values.copy()
            v[:2] += -0.03 * h * np.array([src[p.wfs].theta_x, src[p.wfs].theta_y])
            p = _pair(p.wfs, p.dm, with_vector(p.misregistration, P, v), p.covariance)
        out.append(p)
    _, reasons = _check(mini_cfg, out)
    (reason,) = reasons
    assert "the pairs of DM1 disagree" in reason and "wrong elevation label" in reason
    assert "scale of 3" in reason, reason
    assert "M4" not in reason and "DM2" not in reason
