"""Zernike polynomials in Noll's order and normalisation, stable to high radial order.

Noll (1976): index ``j ≥ 1``; radial order ``n``, azimuthal frequency ``m`` (``m ≤ n``,
``n − m`` even). ``Z_j = √(n+1) R_n^0(ρ)`` for ``m = 0``; otherwise
``√(2(n+1)) R_n^m(ρ) cos(mθ)`` for even ``j`` and ``… sin(mθ)`` for odd ``j``. Each has unit
RMS over the unit disc. ``θ`` is counted from +x (array axis 1) towards +y (axis 0), so
``Z2 ∝ x`` (tip), ``Z3 ∝ y`` (tilt), ``Z4`` focus, ``Z5 ∝ 2xy`` (astigmatism at 45°),
``Z6 ∝ x² − y²`` (astigmatism at 0°).

The radial polynomials come from Kintner's three-term recurrence in ``n`` at fixed ``m``
(Kintner 1976; Chong et al. 2003), seeded with ``R_m^m = ρ^m`` and
``R_{m+2}^m = (m+2)ρ^{m+2} − (m+1)ρ^m``. Unlike the explicit factorial sum, whose terms
grow like ``binomial(n, n/2)`` and cancel, the recurrence stays accurate to ~1e-13 at
radial orders of a few hundred.
"""

from __future__ import annotations

import math

import numpy as np


def noll_to_nm(j: int) -> tuple[int, int]:
    """(n, m) of Noll index ``j``; ``m`` is signed: > 0 cosine (even j), < 0 sine (odd j)."""
    if j < 1:
        raise ValueError(f"Noll index must be ≥ 1, got {j}")
    n = int((math.isqrt(8 * (j - 1) + 1) - 1) // 2)
    first = n * (n + 1) // 2 + 1  # first Noll index of radial order n
    k = j - first  # 0..n, position within the order, |m| non-decreasing
    # n even: k=0 → 0, k=1,2 → 2, k=3,4 → 4 …; n odd: k=0,1 → 1, k=2,3 → 3 …
    am = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    if am == 0:
        return n, 0
    return n, am if j % 2 == 0 else -am


def nm_to_noll(n: int, m: int) -> int:
    """Noll index of (n, m), ``m`` signed as in :func:`noll_to_nm`."""
    if n < 0 or abs(m) > n or (n - abs(m)) % 2:
        raise ValueError(f"invalid (n, m) = ({n}, {m})")
    first = n * (n + 1) // 2 + 1
    for j in range(first, first + n + 1):
        if noll_to_nm(j) == (n, m):
            return j
    raise AssertionError("unreachable")  # pragma: no cover


def radial_polynomials(m: int, n_max: int, rho: np.ndarray) -> dict[int, np.ndarray]:
    """``{n: R_n^m(ρ)}`` for ``n = m, m+2, …, ≤ n_max`` by Kintner's recurrence (m ≥ 0)."""
    rho = np.asarray(rho, dtype=float)
    m = abs(m)
    out: dict[int, np.ndarray] = {}
    if n_max < m:
        return out
    rm = rho**m
    out[m] = rm
    if n_max >= m + 2:
        out[m + 2] = (m + 2) * rho ** (m + 2) - (m + 1) * rm
    r2 = rho * rho
    for n in range(m + 4, n_max + 1, 2):
        k1 = (n + m) * (n - m) * (n - 2) / 2.0
        k2 = 2.0 * n * (n - 1) * (n - 2)
        k3 = -(m * m) * (n - 1) - n * (n - 1) * (n - 2)
        k4 = -n * (n + m - 2) * (n - m - 2) / 2.0
        out[n] = ((k2 * r2 + k3) * out[n - 2] + k4 * out[n - 4]) / k1
    return out


def radial_polynomial(n: int, m: int, rho: np.ndarray) -> np.ndarray:
    """``R_n^m(ρ)`` (Kintner's recurrence)."""
    if (n - abs(m)) % 2 or abs(m) > n:
        raise ValueError(f"invalid (n, m) = ({n}, {m})")
    return radial_polynomials(abs(m), n, rho)[n]


def zernike_polar(j: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll Zernike ``Z_j(ρ, θ)`` (unit RMS over the unit disc; not masked outside it)."""
    return zernike_basis_polar([j], rho, theta)[..., 0]


def zernike_basis_polar(js, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Stack ``(..., len(js))`` of Noll Zernikes at (ρ, θ); recurrences shared per ``|m|``."""
    rho = np.asarray(rho, dtype=float)
    theta = np.asarray(theta, dtype=float)
    js = [int(j) for j in js]
    nms = [noll_to_nm(j) for j in js]
    out = np.empty(np.broadcast_shapes(rho.shape, theta.shape) + (len(js),))
    by_m: dict[int, int] = {}
    for n, m in nms:
        by_m[abs(m)] = max(by_m.get(abs(m), 0), n)
    for am, n_max in by_m.items():
        radial = radial_polynomials(am, n_max, rho)
        for col, (n, m) in enumerate(nms):
            if abs(m) != am:
                continue
            if m == 0:
                out[..., col] = math.sqrt(n + 1) * radial[n]
            elif m > 0:
                out[..., col] = math.sqrt(2 * (n + 1)) * radial[n] * np.cos(am * theta)
            else:
                out[..., col] = math.sqrt(2 * (n + 1)) * radial[n] * np.sin(am * theta)
    return out


def zernike_basis(js, x: np.ndarray, y: np.ndarray, radius: float) -> np.ndarray:
    """Noll Zernikes at Cartesian points (x, y) [m] on a disc of ``radius`` [m].

    Returns ``(..., len(js))``, dimensionless (1 m RMS of OPD per 1 m of coefficient over
    the full disc); not masked outside the disc.
    """
    x = np.asarray(x, dtype=float) / radius
    y = np.asarray(y, dtype=float) / radius
    return zernike_basis_polar(js, np.hypot(x, y), np.arctan2(y, x))
