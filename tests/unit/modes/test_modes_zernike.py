"""Zernike polynomials: Noll ordering, closed forms, exact sums, high orders, orthonormality."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy.special import eval_jacobi

from morfeo_calib.modes.zernike import (
    nm_to_noll,
    noll_to_nm,
    radial_polynomial,
    zernike_basis,
    zernike_basis_polar,
)

NOLL_TABLE = {
    1: (0, 0),
    2: (1, 1),
    3: (1, -1),
    4: (2, 0),
    5: (2, -2),
    6: (2, 2),
    7: (3, -1),
    8: (3, 1),
    9: (3, -3),
    10: (3, 3),
    11: (4, 0),
    12: (4, 2),
    13: (4, -2),
    14: (4, 4),
    15: (4, -4),
    16: (5, 1),
    17: (5, -1),
    18: (5, 3),
    19: (5, -3),
    20: (5, 5),
    21: (5, -5),
    22: (6, 0),
}  # Noll (1976), Table 1: even j cosine (m > 0), odd j sine (m < 0)


def test_noll_table_and_roundtrip():
    for j, nm in NOLL_TABLE.items():
        assert noll_to_nm(j) == nm
    seen = set()
    for j in range(1, 600):
        n, m = noll_to_nm(j)
        assert abs(m) <= n and (n - abs(m)) % 2 == 0
        assert nm_to_noll(n, m) == j
        seen.add((n, m))
    assert len(seen) == 599


def test_closed_forms_low_orders():
    rng = np.random.default_rng(1)
    r = np.sqrt(rng.uniform(0, 1, 200))
    t = rng.uniform(-math.pi, math.pi, 200)
    s3, s6, s8, s5 = math.sqrt(3), math.sqrt(6), math.sqrt(8), math.sqrt(5)
    expect = {
        1: np.ones_like(r),
        2: 2 * r * np.cos(t),
        3: 2 * r * np.sin(t),
        4: s3 * (2 * r**2 - 1),
        5: s6 * r**2 * np.sin(2 * t),
        6: s6 * r**2 * np.cos(2 * t),
        7: s8 * (3 * r**3 - 2 * r) * np.sin(t),
        8: s8 * (3 * r**3 - 2 * r) * np.cos(t),
        9: s8 * r**3 * np.sin(3 * t),
        10: s8 * r**3 * np.cos(3 * t),
        11: s5 * (6 * r**4 - 6 * r**2 + 1),
    }
    z = zernike_basis_polar(list(expect), r, t)
    for col, (_, ref) in enumerate(expect.items()):
        np.testing.assert_allclose(z[:, col], ref, rtol=0, atol=1e-14)


def test_cartesian_axes():
    # Z2 ∝ x (axis 1), Z3 ∝ y (axis 0), Z5 ∝ 2xy, Z6 ∝ x² − y² on a disc of radius R.
    x = np.array([0.3, -1.2, 0.0])
    y = np.array([0.5, 0.1, -2.0])
    R = 2.5
    z = zernike_basis([2, 3, 5, 6], x, y, R)
    np.testing.assert_allclose(z[:, 0], 2 * x / R, atol=1e-15)
    np.testing.assert_allclose(z[:, 1], 2 * y / R, atol=1e-15)
    np.testing.assert_allclose(z[:, 2], math.sqrt(6) * 2 * x * y / R**2, atol=1e-15)
    np.testing.assert_allclose(z[:, 3], math.sqrt(6) * (x**2 - y**2) / R**2, atol=1e-15)


def _radial_exact(n: int, m: int, rho: Fraction) -> Fraction:
    """Factorial sum in exact rational arithmetic (no cancellation error)."""
    total = Fraction(0)
    for k in range((n - m) // 2 + 1):
        c = (-1) ** k * math.factorial(n - k)
        c //= (
            math.factorial(k) * math.factorial((n + m) // 2 - k) * math.factorial((n - m) // 2 - k)
        )
        total += c * rho ** (n - 2 * k)
    return total


@pytest.mark.parametrize("n,m", [(10, 0), (21, 3), (30, 2), (40, 0), (41, 7), (50, 24)])
def test_recurrence_matches_exact_factorial_sum(n, m):
    rhos = [Fraction(k, 32) for k in range(0, 33)]
    got = radial_polynomial(n, m, np.array([float(r) for r in rhos]))
    ref = np.array([float(_radial_exact(n, m, r)) for r in rhos])
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-12)


@pytest.mark.parametrize("n,m", [(100, 0), (151, 9), (200, 40), (300, 2)])
def test_high_orders_match_jacobi(n, m):
    # R_n^m(ρ) = (−1)^((n−m)/2) ρ^m P_{(n−m)/2}^{(m,0)}(1 − 2ρ²)
    rho = np.linspace(0, 1, 257)
    k = (n - m) // 2
    ref = (-1) ** k * rho**m * eval_jacobi(k, m, 0, 1 - 2 * rho**2)
    got = radial_polynomial(n, m, rho)
    assert abs(got[-1] - 1.0) < 1e-12  # R_n^m(1) = 1
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)


def test_orthonormal_on_unit_disc():
    js = list(range(1, 67))  # radial orders 0 … 10
    xg, wg = np.polynomial.legendre.leggauss(40)
    rho = 0.5 * (xg + 1)
    wr = 0.5 * wg * rho  # ∫ … ρ dρ
    nt = 64
    theta = 2 * np.pi * np.arange(nt) / nt
    rr, tt = np.meshgrid(rho, theta, indexing="ij")
    w = (wr[:, None] * np.full(nt, 2 * np.pi / nt)[None, :]).ravel() / np.pi
    z = zernike_basis_polar(js, rr.ravel(), tt.ravel())
    gram = (z * w[:, None]).T @ z
    np.testing.assert_allclose(gram, np.eye(len(js)), atol=1e-12)
