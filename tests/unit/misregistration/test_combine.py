"""MCAO combination of SPRINT pair estimates (synthetic pairs through the forward model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.misregistration.combine import (
    CombinationError,
    WFSPupil,
    combine_pairs,
    decompose,
    effective_misregistration,
)
from morfeo_calib.misregistration.parameters import PairEstimate, vector, with_vector
from morfeo_calib.optics.misregistration import Misregistration

P = ("shift_x", "shift_y", "rotation", "magnification")
SD = np.array([1e-3, 1e-3, 1e-5, 1e-5])  # pair standard deviations (m, m, rad, 1)
ZENITH = 30.0


def _pair(wfs, dm, m, cov, valid=True, reason=""):
    return PairEstimate(wfs, dm, P, m, cov, valid, reason, True, 3, 0, np.ones(3), (), 0.9, 0.01)


def _truth(cfg, rng):
    dms = {
        d.name: Misregistration(
            rng.normal(0, 0.05), rng.normal(0, 0.05), rng.normal(0, 2e-3), rng.normal(0, 3e-3)
        )
        for d in cfg.dms
    }
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    wfs = {
        w: WFSPupil(
            rng.normal(0, 0.02), rng.normal(0, 0.02), rng.normal(0, 1e-3), rng.normal(0, 1e-3)
        )
        for w in lgs
    }
    return dms, wfs


def _synth(cfg, dms, wfs, rng, sd=SD, noise=True):
    cov = np.diag(sd**2)
    out = []
    for w in wfs:
        wm = next(x for x in cfg.wfs if x.name == w)
        src = derived.wfs_source(cfg, wm, ZENITH)
        for d in cfg.dms:
            if d.name not in dms:
                continue
            g = effective_misregistration(
                dms[d.name], wfs[w], src.theta_x, src.theta_y, src.range_m, d.conjugation_m
            )
            y = vector(g, P) + (rng.normal(0, 1, 4) * sd if noise else 0.0)
            out.append(_pair(w, d.name, with_vector(g, P, y), cov))
    return out


def _k(cfg, dm):
    h = next(d.conjugation_m for d in cfg.dms if d.name == dm)
    return 1.0 - h / derived.lgs_range_m(cfg, ZENITH)


def _gauged_truth(cfg, dms, wfs):
    """The truth moved along the common-shift null space to the minimum-norm WFS gauge."""
    mean = np.mean([[p.shift_x_m, p.shift_y_m] for p in wfs.values()], axis=0)
    g_wfs = {
        w: WFSPupil(p.shift_x_m - mean[0], p.shift_y_m - mean[1], p.rotation_rad, p.magnification)
        for w, p in wfs.items()
    }
    g_dms = {
        d: m.with_(
            shift_x_m=m.shift_x_m - _k(cfg, d) * mean[0],
            shift_y_m=m.shift_y_m - _k(cfg, d) * mean[1],
        )
        for d, m in dms.items()
    }
    return g_dms, g_wfs


def test_decompose_inverts_dm_to_beam():
    m = Misregistration(0.1, -0.2, 0.03, 0.01, 0.004, -0.002)
    back = decompose(m.dm_to_beam())
    for n in Misregistration.parameter_names():
        assert getattr(back, n) == pytest.approx(getattr(m, n), abs=1e-14)


def test_wfs_shift_maps_to_minus_k_delta_and_rotation_about_footprint_centre():
    d = 6500.0
    h_lgs = 100e3
    th = (1e-4, -2e-4)
    g = effective_misregistration(Misregistration(), WFSPupil(0.05, 0.0), *th, h_lgs, d)
    assert g.shift_x_m == pytest.approx(-(1 - d / h_lgs) * 0.05, rel=1e-12)
    assert g.rotation_rad == pytest.approx(0.0, abs=1e-15)
    # rotation φ about the footprint centre c = θh: DM rotated by −φ, shift c − R(−φ)c
    phi = 1e-3
    g = effective_misregistration(Misregistration(), WFSPupil(rotation_rad=phi), *th, h_lgs, d)
    c = np.array(th) * d
    r = np.array([[math.cos(-phi), -math.sin(-phi)], [math.sin(-phi), math.cos(-phi)]])
    assert g.rotation_rad == pytest.approx(-phi, rel=1e-12)
    np.testing.assert_allclose([g.shift_x_m, g.shift_y_m], c - r @ c, rtol=1e-9)


def test_recovers_dms_and_wfs_in_gauge_and_reports_common_shift(mini_cfg):
    rng = np.random.default_rng(1)
    dms, wfs = _truth(mini_cfg, rng)
    res = combine_pairs(mini_cfg, _synth(mini_cfg, dms, wfs, rng), ZENITH)
    assert len(res.used) == 18 and res.skipped == ()
    assert res.dof == 72 - 34
    assert 0.4 < res.chi2_per_dof < 1.8
    # exactly two unobservable combinations: the common WFS-pupil shift along x and y
    assert len(res.degeneracies) == 2
    for dg, axis in zip(res.degeneracies, ("shift_x", "shift_y"), strict=True):
        assert dg.relative < 1e-9
        assert f"common {axis} of all WFS pupils" in dg.description
        assert "every DM shifted by k_d·δ" in dg.description
        v = dg.vector
        ref = v[f"LGSWFS1.{axis}"]
        for d in ("M4", "DM2", "DM1"):
            assert v[f"{d}.{axis}"] / ref == pytest.approx(_k(mini_cfg, d), rel=1e-6)
    g_dms, g_wfs = _gauged_truth(mini_cfg, dms, wfs)
    worst = 0.0
    for d, m in g_dms.items():
        err = vector(res.dms[d], P) - vector(m, P)
        z = err / res.dm_std(d)
        worst = max(worst, float(np.max(np.abs(z))))
    for w, p in g_wfs.items():
        err = res.wfs[w].values() - p.values()
        z = err / np.sqrt(np.diag(res.wfs_covariance[w]))
        worst = max(worst, float(np.max(np.abs(z))))
    assert worst < 4.5  # normalised errors of 36 parameters
    # gauge: the estimated WFS shifts have zero mean
    mean = np.mean([[p.shift_x_m, p.shift_y_m] for p in res.wfs.values()], axis=0)
    np.testing.assert_allclose(mean, 0.0, atol=1e-9)


def test_noise_free_recovery_is_exact_in_gauge(mini_cfg):
    rng = np.random.default_rng(2)
    dms, wfs = _truth(mini_cfg, rng)
    res = combine_pairs(mini_cfg, _synth(mini_cfg, dms, wfs, rng, noise=False), ZENITH)
    g_dms, g_wfs = _gauged_truth(mini_cfg, dms, wfs)
    for d, m in g_dms.items():
        np.testing.assert_allclose(vector(res.dms[d], P), vector(m, P), atol=1e-9)
    for w, p in g_wfs.items():
        np.testing.assert_allclose(res.wfs[w].values(), p.values(), atol=1e-9)
    assert res.chi2 < 1e-6


def test_single_wfs_per_dm_reduces_to_the_pair_estimate(mini_cfg):
    rng = np.random.default_rng(3)
    dms, wfs = _truth(mini_cfg, rng)
    est = [e for e in _synth(mini_cfg, dms, wfs, rng) if e.wfs == "LGSWFS2"]
    res = combine_pairs(mini_cfg, est, ZENITH)
    assert res.wfs_estimated == ()
    for e in est:
        np.testing.assert_allclose(vector(res.dms[e.dm], P), e.values, atol=1e-15)
        np.testing.assert_allclose(res.dm_covariance[e.dm], e.covariance, rtol=1e-6, atol=1e-18)
    assert res.dof == 0 and math.isnan(res.chi2_per_dof)


def test_estimate_wfs_false_is_the_weighted_mean(mini_cfg):
    rng = np.random.default_rng(4)
    dms, wfs = _truth(mini_cfg, rng)
    est = _synth(mini_cfg, dms, wfs, rng)
    res = combine_pairs(mini_cfg, est, ZENITH, estimate_wfs=False)
    for d in ("M4", "DM2", "DM1"):
        own = [e for e in est if e.dm == d]
        np.testing.assert_allclose(
            vector(res.dms[d], P), np.mean([e.values for e in own], axis=0), rtol=1e-10
        )
        np.testing.assert_allclose(res.dm_std(d), SD / math.sqrt(len(own)), rtol=1e-8)
    assert res.degeneracies == ()


def test_inconsistent_pairs_raise_chi2_and_invalid_pairs_are_skipped(mini_cfg):
    rng = np.random.default_rng(5)
    dms, wfs = _truth(mini_cfg, rng)
    est = _synth(mini_cfg, dms, wfs, rng)
    good = combine_pairs(mini_cfg, est, ZENITH)
    bad = list(est)
    i = next(k for k, e in enumerate(bad) if (e.wfs, e.dm) == ("LGSWFS3", "DM2"))
    e = bad[i]
    bad[i] = _pair(
        e.wfs, e.dm, e.misregistration.with_(rotation_rad=e.values[2] + 3e-4), e.covariance
    )
    worse = combine_pairs(mini_cfg, bad, ZENITH)
    assert worse.chi2_per_dof > 10 * good.chi2_per_dof
    bad[i] = _pair(e.wfs, e.dm, e.misregistration, e.covariance, valid=False, reason="diverged")
    skipped = combine_pairs(mini_cfg, bad, ZENITH)
    assert ("LGSWFS3", "DM2") not in skipped.used
    assert skipped.skipped == (("LGSWFS3", "DM2", "diverged"),)
    assert skipped.chi2_per_dof < 2.0


def test_nothing_valid_raises(mini_cfg):
    e = _pair("LGSWFS1", "M4", Misregistration(), np.diag(SD**2), valid=False, reason="x")
    with pytest.raises(CombinationError, match="no valid pair"):
        combine_pairs(mini_cfg, [e], ZENITH)
    e = _pair("LGSWFS1", "M4", Misregistration(), np.zeros((4, 4)))
    with pytest.raises(CombinationError, match="no valid pair"):
        combine_pairs(mini_cfg, [e], ZENITH)


def test_null_space_description_does_not_depend_on_the_svd_basis(mini_cfg):
    """Any orthonormal basis of the null space (rotation, signs) gives the same vectors."""
    from morfeo_calib.misregistration.combine import _simple_basis

    rng = np.random.default_rng(7)
    n_dm, n = 12, 20
    v0, _ = np.linalg.qr(rng.normal(size=(n, 3)))
    v0[:, 0] = 0.0
    v0[n_dm:, 0] = 1.0  # a common direction with equal WFS components (tied pivots)
    v0[:n_dm, 0] = rng.normal(size=n_dm)
    v0, _ = np.linalg.qr(v0)
    ref = _simple_basis(v0, n_dm)
    for _ in range(5):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        other = _simple_basis(v0 @ (q * rng.choice([-1.0, 1.0], 3)), n_dm)
        for a, b in zip(ref, other, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_degeneracies_do_not_depend_on_the_blas_thread_count(mini_cfg):
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(1)
    dms, wfs = _truth(mini_cfg, rng)
    est = _synth(mini_cfg, dms, wfs, rng)
    out = []
    for n in (1, 2):
        with threadpool_limits(limits=n):
            out.append(combine_pairs(mini_cfg, est, ZENITH).degeneracies)
    assert [d.description for d in out[0]] == [d.description for d in out[1]]
    for a, b in zip(*out, strict=True):
        assert a.vector.keys() == b.vector.keys()
        for k, v in a.vector.items():
            assert b.vector[k] == pytest.approx(v, rel=1e-8, abs=1e-12)
