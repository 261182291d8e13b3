"""MMSE tomographic reconstructor (seed Eq. mmse) through a Cholesky factorization.

    R = (Dᵀ Cn⁻¹ D + Cφ⁻¹)⁻¹ Dᵀ Cn⁻¹ = N⁻¹ Dᵀ Cn⁻¹

Shapes follow DESIGN.md: ``D[slope, mode]`` (m × n), ``R[mode, slope]`` (n × m),
projection ``P[dm_command, layer_mode]`` (r × n). Inputs are plain arrays:

* ``cn_inv`` — the inverse noise covariance, one of: a
  :class:`~morfeo_calib.sensors.noise.StackedNoise` / ``SlopeNoise`` (block-sparse noise
  *covariance*; Cn⁻¹ is applied through its 2×2 whitening blocks ``W``, ``Wᵀ W = Cn⁻¹``),
  a 1-D array (the diagonal of Cn⁻¹), a dense 2-D array or a SciPy sparse matrix;
* ``cphi_inv`` — the inverse prior (turbulence) covariance of the layer modes: a dense
  (n × n) array, a 1-D array (its diagonal), or a sequence of dense blocks (block
  diagonal, one per layer, in mode order); see :func:`invert_prior_blocks`.

No explicit inverse of ``N`` is formed: ``N`` is factored in place (LAPACK ``?potrf`` or
the blocked factorization of :mod:`.cholesky`), then two triangular solves are applied.
With a noise object or a diagonal ``cn_inv``, ``N = GᵀG + Cφ⁻¹`` with ``G = W D`` is
computed on its lower triangle only (half the flops of a general product), by GEMM
panels and small ``syrk`` diagonal blocks.

:func:`projected_reconstructor` computes ``P N⁻¹ Dᵀ Cn⁻¹`` without storing ``R``: it
solves with ``Pᵀ`` as right-hand side (2·n²·r flops instead of 2·n²·m) and multiplies
by ``Dᵀ Cn⁻¹`` last. Diagnostics: LAPACK condition estimate of ``N`` (``?pocon``), the
extreme diagonal entries of the Cholesky factor, and the relative residual of the solve
on a few random columns, evaluated with the original operators (not the overwritten
``N``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography import _blas
from morfeo_calib.tomography.cholesky import (
    CholeskyFactor,
    Method,
    cholesky,
    cholesky_flops,
    lower_update_,
    one_norm_symmetric,
)


@dataclass
class MMSEDiagnostics:
    """Conditioning and accuracy figures of one factorization and solve."""

    dtype: str
    method: str
    n_modes: int
    rcond: float
    chol_diag_min: float
    chol_diag_max: float
    residual: float
    timings_s: dict = field(default_factory=dict)
    flops: dict = field(default_factory=dict)

    @property
    def condition_estimate(self) -> float:
        """Estimate of the 1-norm condition number of ``N`` (``1/rcond``)."""
        return 1.0 / self.rcond if self.rcond > 0 else float("inf")


# ------------------------------------------------------------------ operators


class _Noise:
    """Uniform access to the accepted forms of ``cn_inv``."""

    def __init__(self, cn_inv):
        if isinstance(cn_inv, SlopeNoise):
            cn_inv = StackedNoise([cn_inv])
        self.obj = cn_inv
        self.kind = (
            "blocks"
            if isinstance(cn_inv, StackedNoise)
            else "sparse"
            if sp.issparse(cn_inv)
            else "diag"
            if np.ndim(cn_inv) == 1
            else "dense"
        )
        if self.kind == "diag":
            self.obj = np.asarray(cn_inv, dtype=float)
            if np.any(self.obj <= 0):
                raise ValueError("diagonal Cn⁻¹ must be positive")

    @property
    def can_whiten(self) -> bool:
        return self.kind in ("blocks", "diag")

    def whiten_rows_(self, a: np.ndarray) -> np.ndarray:
        if self.kind == "blocks":
            return self.obj.whiten_rows_(a)
        a *= np.sqrt(self.obj).astype(a.dtype).reshape((-1,) + (1,) * (a.ndim - 1))
        return a

    def whiten_cols_(self, a: np.ndarray) -> np.ndarray:
        if self.kind == "blocks":
            return self.obj.whiten_cols_(a)
        a *= np.sqrt(self.obj).astype(a.dtype)
        return a

    def apply(self, a: np.ndarray) -> np.ndarray:
        """``Cn⁻¹ a`` (rows are slopes), same dtype as ``a``."""
        if self.kind == "blocks":
            return self.obj.apply_inverse(a)
        if self.kind == "diag":
            return (self.obj.reshape((-1,) + (1,) * (a.ndim - 1)) * a).astype(a.dtype)
        return np.asarray(self.obj @ a).astype(a.dtype, copy=False)


class _Prior:
    """Uniform access to the accepted forms of ``cphi_inv``."""

    def __init__(self, cphi_inv, n: int):
        if isinstance(cphi_inv, np.ndarray) and cphi_inv.ndim in (1, 2):
            self.kind = "diag" if cphi_inv.ndim == 1 else "dense"
            self.obj = cphi_inv
            if cphi_inv.shape[0] != n:
                raise ValueError(f"prior has size {cphi_inv.shape[0]}, D has {n} modes")
        else:
            self.kind = "blocks"
            self.blocks = [np.asarray(b) for b in cphi_inv]
            self.offsets = np.cumsum([0] + [b.shape[0] for b in self.blocks])
            if self.offsets[-1] != n:
                raise ValueError(f"prior blocks cover {self.offsets[-1]} modes, D has {n}")

    def add_to_(self, nmat: np.ndarray) -> None:
        if self.kind == "diag":
            idx = np.arange(nmat.shape[0])
            nmat[idx, idx] += self.obj.astype(nmat.dtype)
        elif self.kind == "dense":
            for j in range(0, nmat.shape[1], 2048):
                nmat[:, j : j + 2048] += self.obj[:, j : j + 2048].astype(nmat.dtype)
        else:
            for b, o in zip(self.blocks, self.offsets[:-1], strict=True):
                nmat[o : o + b.shape[0], o : o + b.shape[0]] += b.astype(nmat.dtype)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``Cφ⁻¹ x`` (rows are modes)."""
        if self.kind == "diag":
            return self.obj.reshape((-1,) + (1,) * (x.ndim - 1)) * x
        if self.kind == "dense":
            return self.obj @ x
        return np.concatenate(
            [b @ x[o : o + b.shape[0]] for b, o in zip(self.blocks, self.offsets[:-1], strict=True)]
        )


def invert_prior_blocks(cphi_blocks: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Inverse of each SPD prior block (one per layer) through its Cholesky factor."""
    out = []
    for b in cphi_blocks:
        c, lower = sla.cho_factor(np.asarray(b, dtype=float), lower=True)
        inv = sla.cho_solve((c, lower), np.eye(b.shape[0]))
        out.append(0.5 * (inv + inv.T))
    return out


def _dtype(d: np.ndarray, dtype) -> np.dtype:
    if dtype is not None:
        dt = np.dtype(dtype)
    else:
        dt = d.dtype if d.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    if dt not in (np.float32, np.float64):
        raise TypeError(f"dtype must be float32 or float64, got {dt}")
    return dt


def _symmetrize_lower_(a: np.ndarray, chunk: int = 2048) -> None:
    """Copy the lower triangle of a square array into its upper triangle, in place."""
    n = a.shape[0]
    for j0 in range(0, n, chunk):
        j1 = min(n, j0 + chunk)
        blk = a[j0:j1, j0:j1]
        blk[np.triu_indices(j1 - j0, 1)] = blk.T[np.triu_indices(j1 - j0, 1)]
        a[j0:j1, j1:] = a[j1:, j0:j1].T


def _whitened(d: np.ndarray, noise: _Noise, dt: np.dtype, overwrite_d: bool) -> np.ndarray:
    contiguous = d.flags.c_contiguous or d.flags.f_contiguous
    g = d if (overwrite_d and d.dtype == dt and contiguous and d.flags.writeable) else None
    if g is None:
        g = np.array(d, dtype=dt, order="F" if d.flags.f_contiguous else "C")
    return noise.whiten_rows_(g)


def _gram_(g: np.ndarray, out: np.ndarray, panel: int = 2048) -> None:
    """``out ← gᵀ g`` (lower triangle of the Fortran-ordered ``out``).

    Column panels: ``syrk`` on each diagonal block, ``gemm`` below it — the same n²m
    flops as one ``syrk``, which OpenBLAS 0.3.30/31 cannot do for large n (see
    :mod:`.cholesky`).
    """
    if g.flags.c_contiguous:
        lower_update_(out, g.T, 1.0, 0.0, panel)
        return
    n = out.shape[0]
    for j in range(0, n, panel):
        jb = min(panel, n - j)
        gj = g[:, j : j + jb]
        _blas.syrk("L", "T", 1.0, gj, 0.0, out[j : j + jb, j : j + jb])
        if j + jb < n:
            _blas.gemm("T", "N", 1.0, g[:, j + jb :], gj, 0.0, out[j + jb :, j : j + jb])


def _normal(d, noise: _Noise, prior: _Prior, dt, overwrite_d: bool, timings: dict):
    """``N`` (Fortran order; its lower triangle is valid) and ``G = W D`` or ``B = Cn⁻¹ D``."""
    m, n = d.shape
    t0 = time.perf_counter()
    # Zeroed, not empty: the Gram fills only the lower triangle, the prior adds whole
    # blocks, and uninitialised memory above the diagonal (unread, but added to) would
    # raise floating-point warnings that depend on what the heap held. Large arrays come
    # zeroed from the kernel either way (no extra pass).
    nmat = np.zeros((n, n), dtype=dt, order="F")
    if noise.can_whiten:
        g = _whitened(d, noise, dt, overwrite_d)
        timings["whiten"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        _gram_(g, nmat)  # lower triangle only
        other = ("G", g)
    else:
        dd = np.asarray(d, dtype=dt)
        b = noise.apply(dd)
        np.matmul(dd.T, b, out=nmat)
        other = ("B", b)
    prior.add_to_(nmat)
    timings["normal"] = time.perf_counter() - t0
    return nmat, other


def normal_matrix(d: np.ndarray, cn_inv, cphi_inv, *, dtype=None) -> np.ndarray:
    """``N = Dᵀ Cn⁻¹ D + Cφ⁻¹`` as a full symmetric Fortran-ordered array."""
    noise, prior = _Noise(cn_inv), _Prior(cphi_inv, d.shape[1])
    nmat = _normal(d, noise, prior, _dtype(d, dtype), False, {})[0]
    _symmetrize_lower_(nmat)
    return nmat


def _factor(nmat, method, block, timings) -> tuple[CholeskyFactor, float]:
    t0 = time.perf_counter()
    anorm = one_norm_symmetric(nmat, lower=True)
    timings["diagnostics"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    f = cholesky(nmat, method=method, block=block, overwrite_a=True)
    timings["cholesky"] = time.perf_counter() - t0
    return f, anorm


def _diagnostics(f, anorm, dt, residual, timings, flops) -> MMSEDiagnostics:
    t0 = time.perf_counter()
    diag = f.diagonal()
    rcond = f.rcond(anorm)
    timings["diagnostics"] = timings.get("diagnostics", 0.0) + time.perf_counter() - t0
    return MMSEDiagnostics(
        dtype=str(dt),
        method=f.method,
        n_modes=f.n,
        rcond=rcond,
        chol_diag_min=float(diag.min()),
        chol_diag_max=float(diag.max()),
        residual=residual,
        timings_s=timings,
        flops=flops,
    )


def _normal_op(x, d_or_g, noise: _Noise, prior: _Prior, whitened: bool, chunk: int = 1024):
    """``N x`` in float64 from the operators (``G`` when ``whitened``, else ``D``).

    Rows of ``G`` are converted to float64 ``chunk`` at a time (no full-size copy).
    Without whitening the noise may couple any rows, so ``D x`` is formed first.
    """
    x = np.asarray(x, dtype=np.float64)
    m = d_or_g.shape[0]
    if whitened:
        out = prior.apply(x).astype(np.float64)
        for i in range(0, m, chunk):
            gi = np.asarray(d_or_g[i : i + chunk], dtype=np.float64)
            out += gi.T @ (gi @ x)
        return out
    y = np.concatenate(
        [np.asarray(d_or_g[i : i + chunk], dtype=np.float64) @ x for i in range(0, m, chunk)]
    )
    y = noise.apply(y)
    out = prior.apply(x).astype(np.float64)
    for i in range(0, m, chunk):
        out += np.asarray(d_or_g[i : i + chunk], dtype=np.float64).T @ y[i : i + chunk]
    return out


def mmse_reconstructor(
    d: np.ndarray,
    cn_inv,
    cphi_inv,
    *,
    dtype=None,
    method: Method = "auto",
    block: int = 512,
    residual_columns: int = 8,
    seed: int = 0,
    overwrite_d: bool = False,
) -> tuple[np.ndarray, MMSEDiagnostics]:
    """``R = (Dᵀ Cn⁻¹ D + Cφ⁻¹)⁻¹ Dᵀ Cn⁻¹`` (n × m) and diagnostics.

    With ``overwrite_d``, a whitening ``cn_inv`` and ``d`` contiguous in ``dtype``, ``R``
    is computed in the memory of ``d`` (``G = W D``, then ``Gᵀ W = Dᵀ Cn⁻¹`` in place,
    then the solve): peak memory ``D`` + ``N`` only, and ``R`` comes back C-ordered when
    ``d`` is Fortran-ordered. The residual is then measured on a random row sketch,
    ``‖Yᵀ(N R − Dᵀ Cn⁻¹)‖ / ‖Yᵀ Dᵀ Cn⁻¹‖`` with ``NY`` and ``Yᵀ Dᵀ Cn⁻¹`` formed from
    the operators before they are overwritten. Otherwise ``R`` is Fortran-ordered and
    the residual is that of a few random columns.
    """
    dt = _dtype(d, dtype)
    noise, prior = _Noise(cn_inv), _Prior(cphi_inv, d.shape[1])
    m, n = d.shape
    flops = {
        "normal": float(n * n * m if noise.can_whiten else 2.0 * n * n * m),
        "cholesky": cholesky_flops(n),
        "solve": 2.0 * n * n * m,
    }
    contiguous = d.flags.c_contiguous or d.flags.f_contiguous
    if overwrite_d and noise.can_whiten and d.dtype == dt and contiguous and d.flags.writeable:
        return _mmse_in_place(d, noise, prior, dt, method, block, residual_columns, seed, flops)
    timings: dict = {}
    nmat = _normal(d, noise, prior, dt, False, timings)[0]  # drop G = W D at once
    f, anorm = _factor(nmat, method, block, timings)
    dd = np.asarray(d, dtype=dt)
    rhs = noise.apply(dd).T  # Dᵀ Cn⁻¹, Fortran-ordered view (n × m)
    rng = np.random.default_rng(seed)
    cols = rng.choice(d.shape[0], size=min(residual_columns, d.shape[0]), replace=False)
    b_cols = np.asarray(rhs[:, cols], dtype=np.float64)
    t0 = time.perf_counter()
    r = f.solve(rhs, overwrite_b=True)
    timings["solve"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = _normal_op(np.asarray(r[:, cols], dtype=np.float64), d, noise, prior, False) - b_cols
    residual = float(np.linalg.norm(res) / np.linalg.norm(b_cols))
    timings["diagnostics"] += time.perf_counter() - t0
    return r, _diagnostics(f, anorm, dt, residual, timings, flops)


def _mmse_in_place(d, noise, prior, dt, method, block, k, seed, flops, chunk: int = 1024):
    """:func:`mmse_reconstructor` in the memory of ``d`` (see there)."""
    timings: dict = {}
    nmat, (_, g) = _normal(d, noise, prior, dt, True, timings)  # g is d, whitened
    t0 = time.perf_counter()
    m, n = g.shape
    y = np.random.default_rng(seed).standard_normal((n, max(1, k)))
    gy = np.empty((m, y.shape[1]))
    ny = prior.apply(y).astype(np.float64)
    for i in range(0, m, chunk):
        gi = np.asarray(g[i : i + chunk], dtype=np.float64)
        gy[i : i + chunk] = gi @ y
        ny += gi.T @ gy[i : i + chunk]
    sketch_rhs = np.array(gy.T)  # Yᵀ Gᵀ, then ← Yᵀ Gᵀ W = Yᵀ Dᵀ Cn⁻¹
    noise.whiten_cols_(sketch_rhs)
    timings["diagnostics"] = time.perf_counter() - t0
    f, anorm = _factor(nmat, method, block, timings)
    t0 = time.perf_counter()
    rhs = noise.whiten_cols_(g.T)  # Gᵀ W = Dᵀ Cn⁻¹ in place (n × m)
    r = f.solve(rhs, overwrite_b=True)
    timings["solve"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    got = np.empty_like(sketch_rhs)
    for j in range(0, m, 4 * chunk):
        got[:, j : j + 4 * chunk] = ny.T @ np.asarray(r[:, j : j + 4 * chunk], dtype=np.float64)
    residual = float(np.linalg.norm(got - sketch_rhs) / np.linalg.norm(sketch_rhs))
    timings["diagnostics"] += time.perf_counter() - t0
    return r, _diagnostics(f, anorm, dt, residual, timings, flops)


def projected_reconstructor(
    d: np.ndarray,
    cn_inv,
    cphi_inv,
    p: np.ndarray,
    *,
    dtype=None,
    method: Method = "auto",
    block: int = 512,
    overwrite_d: bool = False,
    overwrite_p: bool = False,
    residual_rows: int = 8,
    seed: int = 0,
) -> tuple[np.ndarray, MMSEDiagnostics]:
    """``P R = P N⁻¹ Dᵀ Cn⁻¹`` (r × m, C order) without forming ``R``.

    ``P N⁻¹`` is obtained by triangular solves with ``Pᵀ`` as right-hand side (in the
    memory of ``p`` when ``overwrite_p`` and ``p`` is C-ordered in ``dtype``), then
    multiplied by ``Dᵀ Cn⁻¹``. With a whitening ``cn_inv`` and ``overwrite_d``, ``D`` is
    overwritten by ``G = W D``. Peak memory is then ``D`` + ``N`` + ``P`` + the result.
    """
    dt = _dtype(d, dtype)
    m, n = d.shape
    if p.shape[1] != n:
        raise ValueError(f"P has {p.shape[1]} columns, D has {n} modes")
    noise, prior = _Noise(cn_inv), _Prior(cphi_inv, n)
    timings: dict = {}
    nmat, (kind, op) = _normal(d, noise, prior, dt, overwrite_d, timings)
    f, anorm = _factor(nmat, method, block, timings)
    rng = np.random.default_rng(seed)
    rows = rng.choice(p.shape[0], size=min(residual_rows, p.shape[0]), replace=False)
    p_rows = np.asarray(p[rows], dtype=np.float64)
    t0 = time.perf_counter()
    pp = p if (overwrite_p and p.dtype == dt and p.flags.c_contiguous) else np.array(p, dt)
    x = f.solve_right(pp, overwrite_p=True)  # P N⁻¹ (r × n)
    timings["solve"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    xr = np.asarray(x[rows], dtype=np.float64)
    whitened = kind == "G"
    res = _normal_op(xr.T, op if whitened else d, noise, prior, whitened).T - p_rows
    residual = float(np.linalg.norm(res) / np.linalg.norm(p_rows))
    timings["diagnostics"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    out = np.empty((p.shape[0], m), dtype=dt)
    if kind == "G":
        # out = X Gᵀ, then out ← out W (so that out = X Dᵀ Wᵀ W = X Dᵀ Cn⁻¹).
        # Column-major view: out.T (m × r) = G Xᵀ; G is op.T transposed (C order) or op.
        ga, ta = (op.T, "T") if op.flags.c_contiguous else (op, "N")
        _blas.gemm(ta, "N", 1.0, ga, x.T, 0.0, out.T)
        noise.whiten_cols_(out)
    else:
        np.matmul(x, op.T, out=out)  # X (Cn⁻¹ D)ᵀ
    timings["product"] = time.perf_counter() - t0
    r_rows = p.shape[0]
    flops = {
        "normal": float(n * n * m if kind == "G" else 2.0 * n * n * m),
        "cholesky": cholesky_flops(n),
        "solve": 2.0 * n * n * r_rows,
        "product": 2.0 * r_rows * n * m,
    }
    return out, _diagnostics(f, anorm, dt, residual, timings, flops)


def wiener_reconstructor(d: np.ndarray, cn, cphi: np.ndarray) -> np.ndarray:
    """The equivalent closed form ``Cφ Dᵀ (D Cφ Dᵀ + Cn)⁻¹`` (dense, float64; for checks).

    ``cn`` is the noise covariance (dense, sparse, or a noise object).
    """
    if isinstance(cn, SlopeNoise):
        cn = cn.to_sparse()
    elif isinstance(cn, StackedNoise):
        cn = cn.to_sparse()
    cn = cn.toarray() if sp.issparse(cn) else np.asarray(cn, dtype=float)
    if cn.ndim == 1:
        cn = np.diag(cn)
    dc = np.asarray(d, float) @ np.asarray(cphi, float)
    s = dc @ np.asarray(d, float).T + cn
    return sla.cho_solve(sla.cho_factor(s, lower=True), dc).T
