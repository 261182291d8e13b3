"""Karhunen–Loève modes of a DM (or zonal layer) for von Kármán turbulence.

**Result.** A modes-to-commands matrix ``M2C[actuator, mode]``: column ``k`` holds the
commands [m] that produce mode ``k`` with **1 m RMS of OPD and zero mean over the
plane's meta-pupil** (the annulus of diameters ``inner_diameter`` … ``diameter``),
modes orthonormal over it, ordered by decreasing turbulence variance; piston is removed.

**Method (double diagonalisation, Gendron 1995).** The meta-pupil is sampled on a regular
grid (``spacing``, default a third of the actuator pitch: Gaussian IFs with c ≥ 0.1 are
then sampled at half their σ or finer), each sample weighted by the fraction of its pixel inside
the annulus (:func:`~morfeo_calib.modes.low_order.plane_grid_samples`, weights ``W``,
total ``Σw``); ``F[point, actuator]`` holds the IFs there. Every quantity uses the same
weighted samples, so the meta-pupil truncation is consistent throughout. The modes are
exactly orthonormal with zero mean on these samples; on a continuous meta-pupil (a 4×
finer sampling) their RMS is 1 within ~0.5 % for the leading modes and a few % for the
last ones, near the DM's cut-off frequency (measured for c = 0.3).

1. Geometric covariance ``G = FᵀWF / Σw``; Cholesky ``G = L Lᵀ`` whitens the commands:
   with ``c = L⁻ᵀ x`` the mean square of ``F c`` over the meta-pupil is ``|x|²``.
2. Fixed leading modes: piston and the Noll Zernikes 2 … ``n_zernike + 1`` on the
   meta-pupil disc, projected on the IF space (``x = L⁻¹ FᵀW z / Σw``, the least-squares
   fit) and Gram–Schmidt orthonormalised in Noll order; the KL modes are computed in
   their orthogonal complement. Piston is never returned, so every mode has zero mean.
   With ``n_zernike = 3`` the first returned modes are tip, tilt and focus as the DM
   best fits them and the KL modes after them are orthogonal to them.
3. Turbulence covariance of the whitened coefficients of the least-squares fit of the
   phase: ``C = L⁻¹ (FᵀW B WF) L⁻ᵀ / (Σw)²`` with ``B[p, q] = B(|p − q|)`` the von Kármán
   phase covariance between samples (:func:`morfeo_calib.atmosphere.vonkarman.phase_covariance`).
   ``B WF`` is a convolution on the sample grid, done by FFT in batches of actuators
   (``B`` is never formed). Diagonalising ``C`` on the complement gives the KL modes and
   their variances [m² of OPD].
4. Canonical form (:mod:`morfeo_calib.modes.canonical`): each KL mode signed, and each
   degenerate cluster of modes (equal variances within 1e-8, e.g. the pairs of odd
   azimuthal order on a square grid) rotated to a fixed alignment with reference
   vectors, so the basis does not depend on LAPACK's rounding (BLAS thread count).

Cost: the FFT convolutions (n_act · N log N) and three dense ``n_act³`` steps (Cholesky,
triangular solves, one symmetric eigen-decomposition; the complement of the fixed modes is
deflated in place, :func:`complement_deflated`, not projected on an explicit basis): M4
(4600 actuators) or the ground layer (5700) take tens of seconds on two cores, about 1 GB
of memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
import scipy.linalg as sla
from scipy import sparse

from morfeo_calib.atmosphere.vonkarman import opd_factor, phase_covariance
from morfeo_calib.modes.canonical import (
    CLUSTER_RTOL,
    canonical_eigenvectors,
    clusters,
    reference_vectors,
)
from morfeo_calib.modes.influence import Influence, influence_matrix
from morfeo_calib.modes.low_order import default_spacing, plane_grid_samples
from morfeo_calib.modes.zernike import zernike_basis

#: Absolute tolerance (× the largest variance) of the KL clusters (degenerate modes),
#: with :data:`~morfeo_calib.modes.canonical.CLUSTER_RTOL`.
KL_CLUSTER_ATOL = 1e-13


@dataclass(frozen=True, eq=False)
class KLBasis:
    """KL modes of one plane.

    ``m2c`` (n_act, n_modes): commands [m] per mode of 1 m RMS OPD over the meta-pupil;
    ``variances`` (n_modes,): turbulence OPD variance of each mode [m²] (leading fixed
    Zernikes first, then non-increasing); ``n_zernike``: how many leading modes are the
    fixed Noll Zernikes 2 … n_zernike + 1.
    """

    m2c: np.ndarray
    variances: np.ndarray
    n_zernike: int
    diameter: float
    inner_diameter: float
    spacing: float


def sampled_covariance(
    f: sparse.spmatrix,
    grid_index: np.ndarray,
    n_side: int,
    spacing: float,
    r0: float,
    L0: float,
    batch: int = 64,
) -> np.ndarray:
    """``Fᵀ B F`` [rad²] for samples on a regular grid (FFT convolution with ``B``).

    ``grid_index`` (N, 2) gives the (row, column) of each sample on the ``n_side``² grid
    of step ``spacing`` [m]; ``f`` is (N × n_act) (weights already applied).
    """
    p = sfft.next_fast_len(2 * n_side - 1, real=True)
    off = np.arange(p)
    off = np.where(off < n_side, off, off - p)  # circular offsets
    kernel = phase_covariance(spacing * np.hypot(off[:, None], off[None, :]), r0, L0)
    kf = sfft.rfft2(kernel)
    iy, ix = grid_index[:, 0], grid_index[:, 1]
    fc = sparse.csc_matrix(f)
    ft = sparse.csr_matrix(f.T)
    n_act = f.shape[1]
    out = np.empty((n_act, n_act))
    for a0 in range(0, n_act, batch):
        a1 = min(a0 + batch, n_act)
        sub = fc[:, a0:a1].tocoo()
        img = np.zeros((a1 - a0, p, p))
        img[sub.col, iy[sub.row], ix[sub.row]] = sub.data
        conv = sfft.irfft2(sfft.rfft2(img, workers=-1) * kf, s=(p, p), workers=-1)
        out[:, a0:a1] = ft @ conv[:, iy, ix].T
    return 0.5 * (out + out.T)


def cluster_end(values: np.ndarray, n: int) -> int:
    """The number of leading ``values`` (sorted, decreasing) to keep so that the first
    ``n`` do not end inside a degenerate cluster (:func:`~morfeo_calib.modes.canonical.
    clusters` with the KL tolerances): ``n``, or the end of the cluster holding value
    ``n − 1``. Within a cluster the eigenvectors are any rotation of each other; only the
    whole cluster has a canonical basis, whose leading vectors are then kept."""
    if n <= 0:
        return 0
    for sl in clusters(values, CLUSTER_RTOL, KL_CLUSTER_ATOL):
        if sl.start < n <= sl.stop:
            return int(sl.stop)
    return n


def complement_deflated(c: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``P c P − σ q qᵀ`` with ``P = I − q qᵀ`` (``q`` orthonormal columns, n × k) and
    ``σ = trace(c)`` (above every eigenvalue of the PSD ``c`` of rank > 1, and of its scale,
    so that the eigen-solver's absolute accuracy ``ε ‖·‖`` stays that of ``c``; 1 for a
    zero ``c``), symmetrised.

    Its eigenvectors of eigenvalue ``≥ 0`` are those of ``c`` restricted to the orthogonal
    complement of ``q`` (the same spectrum as ``Q⊥ᵀ c Q⊥`` for an orthonormal basis ``Q⊥``
    of that complement), and its ``k`` others, of eigenvalue ``−σ``, span ``q``: the
    complement's eigen-decomposition in the full space, with O(n² k) work instead of the
    ``6 n³`` of forming ``Q⊥``, ``Q⊥ᵀ c Q⊥`` and mapping its eigenvectors back.
    """
    cq = c @ q
    qcq = q.T @ cq
    tr = float(np.trace(c))
    sigma = tr if tr > 0 else 1.0
    out = c - cq @ q.T
    out -= q @ cq.T
    out += q @ (qcq - sigma * np.eye(q.shape[1])) @ q.T
    return 0.5 * (out + out.T)


def kl_basis(
    positions: np.ndarray,
    influence: Influence,
    diameter: float,
    r0: float,
    L0: float,
    inner_diameter: float = 0.0,
    n_modes: int | None = None,
    n_zernike: int = 0,
    wavelength: float = 500e-9,
    spacing: float | None = None,
    jitter: float = 1e-12,
) -> KLBasis:
    """KL basis (module docstring) of the IFs at ``positions`` on a meta-pupil.

    ``r0`` [m] at ``wavelength`` [m] and ``L0`` [m] set the variances (``L0`` also the
    shape of the modes); ``n_modes`` (default all) counts the returned modes including
    the ``n_zernike`` leading fixed Zernikes.
    """
    positions = np.asarray(positions, dtype=float)
    n_act = len(positions)
    total = n_act - 1 if n_modes is None else int(n_modes)
    if total > n_act - 1:
        raise ValueError(f"{total} modes requested, the IFs carry {n_act - 1} without piston")
    h = default_spacing(positions, influence, 1.0 / 3.0) if spacing is None else spacing
    pts, wts, index, n_side = plane_grid_samples(diameter, inner_diameter, h)
    wsum = float(wts.sum())
    f = influence_matrix(positions, influence, pts)
    fw = sparse.diags(wts) @ f  # W F
    g = (f.T @ fw).toarray() / wsum
    g[np.diag_indices_from(g)] += jitter * np.trace(g) / n_act
    chol = sla.cholesky(g, lower=True, check_finite=False)
    del g

    # Fixed leading modes: piston + Z2 … Z_{n_zernike+1}, in whitened coordinates.
    z = zernike_basis(range(1, n_zernike + 2), pts[:, 0], pts[:, 1], 0.5 * diameter)
    xz = sla.solve_triangular(chol, np.asarray(fw.T @ z) / wsum, lower=True)
    q_fixed, r = np.linalg.qr(xz, mode="reduced")
    q_fixed *= np.sign(np.diag(r))[None, :]

    c = sampled_covariance(fw, index, n_side, h, r0, L0)
    c *= opd_factor(wavelength) / wsum**2
    c = sla.solve_triangular(chol, c, lower=True)
    c = sla.solve_triangular(chol, c.T, lower=True)  # L⁻¹ (FᵀBF) L⁻ᵀ
    c = 0.5 * (c + c.T)

    n_fixed = min(n_zernike, total)
    n_kl = total - n_fixed
    cp = complement_deflated(c, q_fixed)
    # scipy's divide-and-conquer driver: several times faster here than numpy.linalg.eigh.
    lam, vec = sla.eigh(cp, driver="evd", overwrite_a=True, check_finite=False)
    del cp
    order = np.argsort(lam)[::-1]
    # the complement's spectrum is the first n_act − k (the fixed directions sit at −σ)
    n_ext = cluster_end(lam[order[: n_act - q_fixed.shape[1]]], n_kl)
    lam, vec = lam[order[:n_ext]], vec[:, order[:n_ext]]
    fixed = q_fixed[:, 1 : 1 + n_fixed]
    w = np.concatenate([fixed, vec], axis=1)
    var_fixed = np.einsum("ij,ij->j", fixed, c @ fixed)
    m2c = sla.solve_triangular(chol.T, w, lower=False)
    # Canonical signs and degenerate subspaces (modes.canonical): the same basis whatever
    # LAPACK's rounding (thread count, machine); the fixed Zernikes are signed by the QR.
    # A degenerate cluster cut by the mode count is made canonical whole, then cut.
    m2c[:, n_fixed:] = canonical_eigenvectors(
        lam,
        m2c[:, n_fixed:],
        atol=KL_CLUSTER_ATOL,
        reference=reference_vectors(n_act, range(n_fixed, n_fixed + n_ext)),
    )
    m2c, lam = m2c[:, :total], lam[:n_kl]
    return KLBasis(
        m2c=m2c,
        variances=np.concatenate([var_fixed, np.maximum(lam, 0.0)]),
        n_zernike=n_fixed,
        diameter=diameter,
        inner_diameter=inner_diameter,
        spacing=h,
    )
