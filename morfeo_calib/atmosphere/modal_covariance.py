"""Von Kármán covariance of modal coefficients on a layer, computed in the Fourier domain.

Spectrum
    Phase power spectral density (k in cycles/m, phase in rad at the wavelength where r0
    is given)::

        Φ(k) = c · r0^(−5/3) · (k² + 1/L0²)^(−11/6),
        c = (24/5 · Γ(6/5))^(5/6) · Γ(11/6)² / (2 π^(11/3)) ≈ 0.022896

    (``L0 = inf``: Kolmogorov). A layer carrying the Cn² fraction ``f`` has
    ``r0_l = r0 · f^(−3/5)``, i.e. its spectrum is ``f · Φ``.

Coefficients
    For a mode set with "analysis functions" ``q_i`` (the linear functionals that give the
    coefficients, ``a_i = ∫ q_i φ``), ``⟨a_i a_j⟩ = ∫ Φ(k) Q_i(k) Q_j*(k) d²k`` with ``Q``
    the Fourier transforms of ``q``.

Units
    Results are phase covariances [rad²] at the wavelength of r0, or, when
    ``r0_wavelength_m`` is given, OPD covariances [m²] (× (λ/2π)², wavelength-independent):
    DESIGN.md mode amplitudes are metres RMS over the pupil the modes are defined on.

Zernike (analytic, Noll 1976)
    Noll-normalised Zernike polynomials (unit RMS over a disc of radius ``R``) have
    ``|Q_j(k)|² = (n+1) [2 J_{n+1}(x)/x]² · (2 cos² mθ | 2 sin² mθ | 1)``, ``x = 2πkR``;
    the covariance of modes with equal ``m`` and parity is
    ``(−1)^((n_i+n_j−2m)/2) √((n_i+1)(n_j+1)) ∫₀^∞ 2πk Φ(k) f_{n_i}(x) f_{n_j}(x) dk`` with
    ``f_n(x) = 2J_{n+1}(x)/x``, and zero otherwise. The radial integral is evaluated by
    Gauss–Legendre panels: logarithmic panels from x = 1e-24 to 1 (they resolve the
    integrable Kolmogorov singularity at 0) and panels of width π/2 up to
    ``x_max = max(400, 12(n_max+1))``, beyond which the integrand (∝ x^(−17/3)) is
    negligible.

Sampled modes (FFT)
    For arbitrary sampled modes (KL, influence functions) the analysis functions are
    those of the weighted least-squares fit ``a = (MᵀWM)⁻¹ MᵀW φ`` on the samples
    (``estimator="least_squares"``) or the weighted projection ``a_i = Σ W M_i φ / Σ W``
    (``"inner_product"``, equal for orthonormal modes). Their discrete Fourier transforms
    are taken on a grid padded to ``padding`` times the support and the k integral is the
    Riemann sum on that grid up to the sampling Nyquist frequency (phase power beyond
    Nyquist is neglected, and for ``L0 = inf`` the k = 0 sample is excluded).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import scipy.fft as sfft
from scipy.special import gamma, jv

#: Von Kármán / Kolmogorov phase PSD constant (≈ 0.0229).
VON_KARMAN_CONSTANT = (
    (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)
    * gamma(11.0 / 6.0) ** 2
    / (2.0 * math.pi ** (11.0 / 3.0))
)


def von_karman_psd(k, r0_m: float, outer_scale_m: float = math.inf) -> np.ndarray:
    """Phase PSD Φ(k) [rad² m²] at spatial frequency ``k`` [cycles/m]."""
    k = np.asarray(k, dtype=float)
    inv_l0_2 = 0.0 if math.isinf(outer_scale_m) else outer_scale_m**-2
    with np.errstate(divide="ignore"):
        return VON_KARMAN_CONSTANT * r0_m ** (-5.0 / 3.0) * (k**2 + inv_l0_2) ** (-11.0 / 6.0)


def _units(r0_wavelength_m: float | None) -> float:
    return 1.0 if r0_wavelength_m is None else (r0_wavelength_m / (2.0 * math.pi)) ** 2


def noll_nm(j: int) -> tuple[int, int]:
    """Radial order ``n`` and azimuthal order ``m ≥ 0`` of Noll index ``j ≥ 1``."""
    if j < 1:
        raise ValueError(f"Noll index must be ≥ 1, got {j}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    p = j - n * (n + 1) // 2  # 1-based position within radial order n
    m = 2 * (p // 2) if n % 2 == 0 else 2 * ((p - 1) // 2) + 1
    return n, m


def _radial_nodes(x_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on (1e-24, x_max) (see module docstring)."""
    g, w = np.polynomial.legendre.leggauss(16)
    edges_log = np.logspace(-24, 0, 49)
    a, b = edges_log[:-1, None], edges_log[1:, None]
    # integrate in u = ln x on each logarithmic panel: dx = x du
    ua, ub = np.log(a), np.log(b)
    u = 0.5 * (ub - ua) * g[None, :] + 0.5 * (ub + ua)
    x1 = np.exp(u)
    w1 = 0.5 * (ub - ua) * w[None, :] * x1
    n_pan = max(1, int(math.ceil((x_max - 1.0) / (math.pi / 2))))
    edges = np.linspace(1.0, 1.0 + n_pan * math.pi / 2, n_pan + 1)
    a, b = edges[:-1, None], edges[1:, None]
    x2 = 0.5 * (b - a) * g[None, :] + 0.5 * (b + a)
    w2 = 0.5 * (b - a) * w[None, :] * np.ones_like(x2)
    return np.concatenate([x1.ravel(), x2.ravel()]), np.concatenate([w1.ravel(), w2.ravel()])


def _radial_kernel(x, radius_m, r0_m, outer_scale_m) -> np.ndarray:
    """``x Φ(x/(2πR)) / (2π R²)``: the measure of ``∫ 2πk Φ(k) (…) dk`` in ``x = 2πkR``."""
    return (
        x
        * von_karman_psd(x / (2 * math.pi * radius_m), r0_m, outer_scale_m)
        / (2 * math.pi * radius_m**2)
    )


def _f_n(orders: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``2 J_{n+1}(x)/x`` for each order (rows) and node (columns)."""
    return 2.0 * jv(orders[:, None] + 1.0, x[None, :]) / x[None, :]


def zernike_covariance(
    noll_indices,
    diameter_m: float,
    r0_m: float,
    outer_scale_m: float = math.inf,
    *,
    fraction: float = 1.0,
    r0_wavelength_m: float | None = None,
) -> np.ndarray:
    """Covariance of Noll Zernike coefficients on a disc of ``diameter_m`` (analytic FT).

    Piston (``j = 1``) needs a finite outer scale. See the module docstring for units.
    """
    js = [int(j) for j in noll_indices]
    if math.isinf(outer_scale_m) and 1 in js:
        raise ValueError("piston variance diverges for a Kolmogorov spectrum (L0 = inf)")
    nm = [noll_nm(j) for j in js]
    orders = np.array(sorted({n for n, _ in nm}))
    radius = 0.5 * diameter_m
    x, w = _radial_nodes(max(400.0, 12.0 * (orders.max() + 1)))
    f = _f_n(orders, x)
    kern = w * _radial_kernel(x, radius, r0_m, outer_scale_m)
    integ = (f * kern[None, :]) @ f.T  # (orders × orders) radial integrals
    pos = {n: i for i, n in enumerate(orders)}
    nj = np.array([n for n, _ in nm])
    mj = np.array([m for _, m in nm])
    parity = np.array([0 if m == 0 else (j % 2) for j, (_, m) in zip(js, nm, strict=True)])
    idx = np.array([pos[n] for n in nj])
    same = (mj[:, None] == mj[None, :]) & (parity[:, None] == parity[None, :])
    sign = (-1.0) ** ((nj[:, None] + nj[None, :] - 2 * mj[:, None]) // 2)
    norm = np.sqrt((nj[:, None] + 1.0) * (nj[None, :] + 1.0))
    cov = np.where(same, sign * norm * integ[idx[:, None], idx[None, :]], 0.0)
    return fraction * _units(r0_wavelength_m) * cov


def piston_removed_variance(
    diameter_m: float,
    r0_m: float,
    outer_scale_m: float = math.inf,
    *,
    fraction: float = 1.0,
    r0_wavelength_m: float | None = None,
) -> float:
    """Spatial variance of the phase over a disc with piston removed (Noll's Δ₁).

    ``∫ Φ(k) [1 − (2J₁(x)/x)²] d²k``; the tail beyond ``x_max`` of the ``1`` term is
    added in closed form, ``(3/5)(k_max² + L0⁻²)^(−5/6) · π c r0^(−5/3)``.
    """
    radius = 0.5 * diameter_m
    x_max = 400.0
    x, w = _radial_nodes(x_max)
    x_end = 1.0 + math.ceil((x_max - 1.0) / (math.pi / 2)) * math.pi / 2
    f0 = _f_n(np.array([0]), x)[0]
    one_minus = 1.0 - f0
    small = x < 0.5
    # 1 − 2J₁(x)/x = −Σ_{k≥1} (−1)^k (x/2)^{2k} / (k!(k+1)!), without cancellation
    xs2 = (0.5 * x[small]) ** 2
    one_minus[small] = -sum(
        (-xs2) ** k / (math.factorial(k) * math.factorial(k + 1)) for k in range(1, 9)
    )
    filt = one_minus * (1.0 + f0)
    core = float(np.sum(w * _radial_kernel(x, radius, r0_m, outer_scale_m) * filt))
    k_end = x_end / (2 * math.pi * radius)
    inv_l0_2 = 0.0 if math.isinf(outer_scale_m) else outer_scale_m**-2
    tail = (
        math.pi
        * VON_KARMAN_CONSTANT
        * r0_m ** (-5.0 / 3.0)
        * 0.6
        * (k_end**2 + inv_l0_2) ** (-5.0 / 6.0)
    )
    return fraction * _units(r0_wavelength_m) * (core + tail)


def noll_residual_variance(
    n_corrected: int, diameter_m: float, r0_m: float, outer_scale_m: float = math.inf
) -> float:
    """Noll's Δ_J [rad²]: phase variance left after removing Zernike modes 1…J."""
    v = piston_removed_variance(diameter_m, r0_m, outer_scale_m)
    if n_corrected <= 1:
        return v
    c = zernike_covariance(range(2, n_corrected + 1), diameter_m, r0_m, outer_scale_m)
    return v - float(np.trace(c))


def analysis_functions(
    modes: np.ndarray,
    weights: np.ndarray | None = None,
    estimator: Literal["least_squares", "inner_product"] = "least_squares",
) -> np.ndarray:
    """Sampled analysis functions ``q_i`` with ``a_i = Σ_x q_i(x) φ(x)``, shape of ``modes``."""
    m = np.asarray(modes, dtype=float)
    wgt = np.ones(m.shape[1:]) if weights is None else np.asarray(weights, dtype=float)
    flat = m.reshape(m.shape[0], -1)
    wf = wgt.ravel()
    if estimator == "inner_product":
        q = flat * wf[None, :] / wf.sum()
    elif estimator == "least_squares":
        gram = (flat * wf[None, :]) @ flat.T
        q = np.linalg.solve(gram, flat * wf[None, :])
    else:
        raise ValueError(f"unknown estimator {estimator!r}")
    return q.reshape(m.shape)


def sampled_mode_covariance(
    modes: np.ndarray,
    pixel_m: float,
    r0_m: float,
    outer_scale_m: float = math.inf,
    *,
    weights: np.ndarray | None = None,
    fraction: float = 1.0,
    r0_wavelength_m: float | None = None,
    estimator: Literal["least_squares", "inner_product"] = "least_squares",
    padding: int = 4,
    k_max: float | None = None,
    chunk: int = 32,
) -> np.ndarray:
    """Covariance of the coefficients of sampled ``modes`` (n_modes, ny, nx) by FFT.

    ``pixel_m`` is the sample spacing [m]; ``weights`` (ny, nx) the pupil weights (e.g. a
    0/1 mask). Memory: 2 × n_modes × n_k float64, with n_k the kept half-plane samples
    (all up to Nyquist, or ``|k| ≤ k_max`` [cycles/m]).
    """
    q = analysis_functions(modes, weights, estimator)
    n_modes, ny, nx = q.shape
    nfft = sfft.next_fast_len(int(padding * max(ny, nx)))
    ky = sfft.fftfreq(nfft, d=pixel_m)
    kx = sfft.rfftfreq(nfft, d=pixel_m)
    kk = np.hypot(ky[:, None], kx[None, :])
    psd = von_karman_psd(kk, r0_m, outer_scale_m)
    if math.isinf(outer_scale_m):
        psd[0, 0] = 0.0
    # Half-plane weights of the real transform: columns 0 and Nyquist count once.
    half = np.full(kx.shape, 2.0)
    half[0] = 1.0
    if nfft % 2 == 0:
        half[-1] = 1.0
    dk2 = (1.0 / (nfft * pixel_m)) ** 2
    keep = np.ones(kk.shape, bool) if k_max is None else kk <= k_max
    scale = np.sqrt((psd * half[None, :] * dk2)[keep])
    g_re = np.empty((n_modes, scale.size))
    g_im = np.empty((n_modes, scale.size))
    for i in range(0, n_modes, chunk):
        spec = sfft.rfft2(q[i : i + chunk], s=(nfft, nfft), workers=-1)[:, keep] * scale
        g_re[i : i + chunk] = spec.real
        g_im[i : i + chunk] = spec.imag
    cov = g_re @ g_re.T + g_im @ g_im.T
    return fraction * _units(r0_wavelength_m) * 0.5 * (cov + cov.T)
