"""The runner's own MMSE reference (runner/mmse_reference.py): its covariance, its
optimality under its own statistics, its blindness to each LGS's tip/tilt/focus."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures
from morfeo_calib.runner.grid import Grid2D
from morfeo_calib.runner.mmse_reference import (
    StationaryCovariance,
    expected_residual,
    lgs_rows,
    mmse_reconstructor,
    noise_covariance,
    runner_statistics,
)
from morfeo_calib.runner.phase_screens import von_karman_variance
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.reference import measured_interaction, reference_reconstructor


@pytest.fixture(scope="module")
def pm(mini_cfg):
    return PhysicalModel(mini_cfg, options=RunnerOptions(duration_s=0.02, subharmonic_levels=0))


@pytest.fixture(scope="module")
def stats(pm):
    return runner_statistics(pm)


def test_stationary_covariance_is_the_von_karman_one_and_its_fft_product_exact():
    g = Grid2D(0.0, 0.0, 0.4, (6, 9))
    lam, r0, l0 = 5e-7, 0.15, 25.0
    c = StationaryCovariance(g, r0, l0, lam)
    dense = c.dense()
    var = von_karman_variance(r0, l0) * (lam / (2 * math.pi)) ** 2
    np.testing.assert_allclose(np.diag(dense), var, rtol=1e-12)
    np.testing.assert_allclose(dense, dense.T, rtol=0, atol=1e-12 * var)
    assert np.linalg.eigvalsh(dense)[0] > -1e-9 * var  # a covariance
    # neighbours decorrelate as the structure function grows: C(0.4 m) < C(0)
    assert dense[0, 1] < var and dense[0, 1] > dense[0, 8]
    x = np.random.default_rng(0).standard_normal((g.size, 5))
    np.testing.assert_allclose(c.apply(x, chunk=2), dense @ x, rtol=1e-10, atol=1e-14 * var)


def test_noise_covariance_is_the_sensors_own(pm):
    n = noise_covariance(pm).toarray()
    s = next(w for w in pm.wfs if w.kind == "lgs")
    k = s.noise.n_valid
    np.testing.assert_allclose(np.diag(n)[: 2 * k], s.noise.variance())
    np.testing.assert_allclose(n[0, k], s.noise.covariance[0, 0, 1])
    assert n.shape == (lgs_rows(pm).size,) * 2


def test_the_mmse_is_blind_to_the_lgs_tip_tilt_focus_and_beats_every_other(pm, stats):
    r = mmse_reconstructor(stats)
    rows = lgs_rows(pm)
    for s in pm.wfs:
        if s.kind == "lgs":
            sig = runner_ttf_signatures(pm, s.name)[rows]
            assert np.linalg.norm(r @ sig) < 1e-9 * np.linalg.norm(r) * np.linalg.norm(sig)
    best = expected_residual(stats, r)
    open_loop = math.sqrt(stats.open_loop / stats.n_points)
    assert 0.2 * open_loop < best < 0.6 * open_loop  # mini at 30° zenith: 252 of 714 nm
    assert expected_residual(stats, 0 * r) == pytest.approx(open_loop, rel=1e-9)
    # the least-squares reference and perturbed or scaled optima are all worse
    ls = reference_reconstructor(pm, measured_interaction(pm), 1e-2)
    assert expected_residual(stats, ls) > 1.05 * best
    rng = np.random.default_rng(1)
    for bad in (1.1 * r, 0.9 * r, r + 0.05 * np.std(r) * rng.standard_normal(r.shape)):
        assert expected_residual(stats, bad) > best


def test_the_modal_optimum_lies_in_the_basis_and_is_the_best_there(pm, stats):
    rng = np.random.default_rng(2)
    basis = rng.standard_normal((pm.n_commands, 60))
    rm = mmse_reconstructor(stats, basis)
    assert rm.shape == (60, lgs_rows(pm).size)
    e = expected_residual(stats, basis @ rm)
    assert e >= expected_residual(stats, mmse_reconstructor(stats)) - 1e-15
    assert expected_residual(stats, basis @ (1.05 * rm)) > e
