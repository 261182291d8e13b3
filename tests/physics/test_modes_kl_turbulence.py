"""KL modes against the analytic von Kármán statistics of Zernike modes (Noll 1976).

Truth: the variance of Noll mode (n, m ≠ 0 or 0) on a disc of diameter D,
σ² = ∫ 2πf Φ(f) (n+1) [2 J_{n+1}(πDf)/(πDf)]² df, integrated here with scipy's quad.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import jv

from morfeo_calib.atmosphere.vonkarman import opd_factor
from morfeo_calib.modes.influence import GaussianInfluence, influence_matrix
from morfeo_calib.modes.kl import kl_basis
from morfeo_calib.modes.low_order import low_order_opd, plane_grid_samples
from morfeo_calib.optics.grids import square_grid_positions

D, R0, L0, LAM = 8.0, 0.155, 25.0, 500e-9


def _noll_variance(n: int) -> float:
    def integrand(f):
        x = math.pi * D * f
        psd = 0.0228955 * R0 ** (-5 / 3) * (f * f + L0**-2) ** (-11 / 6)
        return 2 * math.pi * f * psd * (n + 1) * (2 * jv(n + 1, x) / x) ** 2

    edges = np.concatenate([[1e-9], np.geomspace(1e-3, 1.0, 30), np.arange(1.25, 40.0, 0.25)])
    total = sum(
        quad(integrand, a, b, epsrel=1e-10)[0] for a, b in zip(edges[:-1], edges[1:], strict=True)
    )
    return total * opd_factor(LAM)


@pytest.fixture(scope="module")
def dm():
    return square_grid_positions(0.5 * D, 0.5), GaussianInfluence(0.5, 0.3)


def test_fixed_zernike_variances_match_noll(dm):
    pos, g = dm
    kl = kl_basis(pos, g, D, R0, L0, n_modes=6, n_zernike=3, wavelength=LAM)
    tip, focus = _noll_variance(1), _noll_variance(2)
    assert kl.variances[0] == pytest.approx(tip, rel=5e-3)
    assert kl.variances[1] == pytest.approx(tip, rel=5e-3)
    assert kl.variances[2] == pytest.approx(focus, rel=5e-3)
    # astigmatisms follow focus (same radial order, Kolmogorov-like degeneracy)
    assert kl.variances[3] == pytest.approx(focus, rel=0.1)


def test_leading_kl_modes_are_tip_tilt_with_maximal_variance(dm):
    pos, g = dm
    kl = kl_basis(pos, g, D, R0, L0, n_modes=10, wavelength=LAM)
    pts, w, _, _ = plane_grid_samples(D, 0.0, 0.125)
    w = w / w.sum()
    s = np.asarray(influence_matrix(pos, g, pts) @ kl.m2c[:, :2])
    tt = np.column_stack([low_order_opd(n, pts[:, 0], pts[:, 1], 0.5 * D) for n in ("tip", "tilt")])
    tt /= np.sqrt(w @ tt**2)
    overlap = (s * w[:, None]).T @ tt  # 2×2, rotation within the degenerate pair
    assert np.linalg.svd(overlap, compute_uv=False).min() ** 2 > 0.97
    # KL maximises the variance: at least the Zernike tilt's, within the fitting error
    assert kl.variances[0] >= 0.995 * _noll_variance(1)
    assert kl.variances[0] == pytest.approx(kl.variances[1], rel=1e-6)
