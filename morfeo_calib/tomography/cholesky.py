"""Cholesky factorization in place (LAPACK or blocked on BLAS-3) and triangular solves.

A symmetric positive-definite matrix ``N`` (n × n) is factored as ``N = L Lᵀ`` in the
memory that holds it, with no copy:

* a Fortran-ordered array is factored in its **lower** triangle;
* a C-ordered array is factored through its transpose view (Fortran-ordered), i.e. in
  its **upper** triangle (``N = Uᵀ U`` with ``U = Lᵀ``).

Only that triangle of the input is referenced. :class:`CholeskyFactor` records which,
and ``(factor.c, factor.lower)`` follows the convention of
:func:`scipy.linalg.cho_factor`, so it can be passed to :func:`scipy.linalg.cho_solve`.

Factorization methods (``"auto"``: LAPACK up to :data:`LAPACK_MAX_ORDER`, blocked above):

* ``"lapack"``: one call of LAPACK ``?potrf`` (OpenBLAS' own recursive, threaded version);
* ``"blocked"``: right-looking blocked Cholesky built on BLAS-3 — for each diagonal block
  of size ``block``: ``potrf`` of the block, ``trsm`` of the panel below it, then the
  trailing update ``A22 ← A22 − L21 L21ᵀ``, either by one ``syrk`` (``update="syrk"``) or
  (``update="gemm"``, the default) on column panels of width ``panel``: ``syrk`` on the
  panel's diagonal block and ``gemm`` below it (no wasted flops). Almost all of
  its n³/3 flops are in the trailing update, i.e. in GEMM kernels.

OpenBLAS 0.3.30/0.3.31 (SkylakeX kernels, the wheels of NumPy 2.4 and SciPy 1.17)
segfaults in ``ssyrk`` for large orders (measured here: n = 26 000 with k = 1024,
n = 34 100 with k ≥ 1024; n ≤ 24 000 fine; cf. numpy/numpy#19685), so the default
update keeps every ``syrk`` call to one ``panel`` × ``panel`` diagonal block.

Solves use two ``trsm`` calls on the caller's right-hand side in place when its layout
allows it (``overwrite_b=True``), so a 35k × 6k right-hand side is never copied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from morfeo_calib.tomography import _blas

Method = Literal["auto", "lapack", "blocked"]

#: Largest order for which ``method="auto"`` uses LAPACK ``?potrf``: OpenBLAS 0.3.30
#: ``spotrf`` segfaults here at n = 34 100 (fine at 26 000), through its ``syrk``.
LAPACK_MAX_ORDER = 24000


@dataclass
class CholeskyFactor:
    """A Cholesky factor held in ``c``; ``lower`` as in :func:`scipy.linalg.cho_factor`."""

    c: np.ndarray
    lower: bool
    method: str = "lapack"

    @property
    def lfactor(self) -> np.ndarray:
        """Fortran-ordered view whose lower triangle is ``L`` (the other triangle is junk)."""
        return self.c if self.lower else self.c.T

    @property
    def n(self) -> int:
        return self.c.shape[0]

    @property
    def dtype(self) -> np.dtype:
        return self.c.dtype

    def diagonal(self) -> np.ndarray:
        return np.diagonal(self.c).copy()

    def rcond(self, anorm: float) -> float:
        """LAPACK reciprocal 1-norm condition estimate; ``anorm`` = ‖N‖₁ before factoring."""
        return _blas.pocon("L", self.lfactor, float(anorm))

    def solve(self, b: np.ndarray, overwrite_b: bool = False) -> np.ndarray:
        """``N⁻¹ b`` for ``b`` of shape (n,) or (n, r); in place in ``b`` when allowed."""
        vec = b.ndim == 1
        x = self._prepare(b.reshape(-1, 1) if vec else b, overwrite_b, rows=True)
        lf = self.lfactor
        if x.flags.f_contiguous:
            _blas.trsm("L", "L", "N", "N", 1.0, lf, x)
            _blas.trsm("L", "L", "T", "N", 1.0, lf, x)
        else:  # C-ordered: solve the transposed system xᵀ ← xᵀ L⁻ᵀ L⁻¹ on the F view
            xt = x.T
            _blas.trsm("R", "L", "T", "N", 1.0, lf, xt)
            _blas.trsm("R", "L", "N", "N", 1.0, lf, xt)
        return x.reshape(-1) if vec else x

    def solve_right(self, p: np.ndarray, overwrite_p: bool = False) -> np.ndarray:
        """``p N⁻¹`` for ``p`` of shape (r, n): triangular solves with ``pᵀ`` as RHS."""
        return self.solve(p.T, overwrite_b=overwrite_p).T

    def _prepare(self, b: np.ndarray, overwrite: bool, rows: bool) -> np.ndarray:
        if b.shape[0] != self.n:
            raise ValueError(f"right-hand side has {b.shape[0]} rows, factor is {self.n}")
        usable = (
            overwrite
            and b.dtype == self.dtype
            and b.flags.writeable
            and (b.flags.f_contiguous or b.flags.c_contiguous)
        )
        return b if usable else np.array(b, dtype=self.dtype, order="F")


def one_norm_symmetric(a: np.ndarray, lower: bool = False, chunk: int = 1024) -> float:
    """‖A‖₁ of a symmetric matrix, in column chunks (no n × n temporary).

    With ``lower`` only the lower triangle of ``a`` is read (the rest may be garbage):
    column ``j`` sums ``Σ_{i≥j} |a_ij| + Σ_{k<j} |a_jk|``.
    """
    n = a.shape[1]
    if not lower:
        best = 0.0
        for j in range(0, n, chunk):
            best = max(best, float(np.abs(a[:, j : j + chunk]).sum(axis=0).max(initial=0.0)))
        return best
    col = np.zeros(n)
    row = np.zeros(n)  # Σ over the strictly lower part of each row
    for j0 in range(0, n, chunk):
        j1 = min(n, j0 + chunk)
        blk = np.abs(a[j0:, j0:j1]).astype(np.float64)
        top = blk[: j1 - j0]
        top[np.triu_indices(j1 - j0, 1)] = 0.0  # above the diagonal: not referenced
        col[j0:j1] += blk.sum(axis=0)
        top[np.diag_indices(j1 - j0)] = 0.0
        row[j0:] += blk.sum(axis=1)
    return float((col + row).max(initial=0.0))


def cholesky(
    a: np.ndarray,
    *,
    method: Method = "auto",
    block: int = 512,
    update: Literal["syrk", "gemm"] = "gemm",
    panel: int = 2048,
    overwrite_a: bool = False,
) -> CholeskyFactor:
    """Factor the SPD matrix ``a`` (see module docstring for the triangle referenced).

    Raises :class:`numpy.linalg.LinAlgError` if the matrix is not positive definite.
    With ``overwrite_a`` and a contiguous float32/float64 input, no copy is made.
    """
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"cholesky needs a square matrix, got shape {a.shape}")
    if not (overwrite_a and a.dtype in (np.float32, np.float64) and a.flags.writeable):
        a = np.array(
            a, dtype=a.dtype if a.dtype in (np.float32, np.float64) else np.float64, order="F"
        )
    elif not (a.flags.f_contiguous or a.flags.c_contiguous):
        a = np.array(a, order="F")
    lower = bool(a.flags.f_contiguous)
    lf = a if lower else a.T
    if method == "auto":
        method = "lapack" if a.shape[0] <= LAPACK_MAX_ORDER else "blocked"
    if method == "lapack":
        info = _blas.potrf("L", lf)
        if info:
            raise np.linalg.LinAlgError(f"leading minor {info} is not positive definite")
    elif method == "blocked":
        blocked_cholesky_(lf, block=block, update=update, panel=panel)
    else:
        raise ValueError(f"unknown Cholesky method {method!r}")
    return CholeskyFactor(a, lower, method)


def blocked_cholesky_(
    lf: np.ndarray,
    block: int = 512,
    update: Literal["syrk", "gemm"] = "gemm",
    panel: int = 2048,
) -> None:
    """Right-looking blocked Cholesky of the lower triangle of a column-major ``lf``.

    ``block``: width of the diagonal blocks (the inner dimension of the trailing update);
    ``panel``: column-panel width of the ``gemm`` trailing update.
    """
    if block < 1:
        raise ValueError("block must be ≥ 1")
    n = lf.shape[0]
    for k in range(0, n, block):
        kb = min(block, n - k)
        a11 = lf[k : k + kb, k : k + kb]
        info = _blas.potrf("L", a11)
        if info:
            raise np.linalg.LinAlgError(f"leading minor {k + info} is not positive definite")
        if k + kb == n:
            break
        a21 = lf[k + kb :, k : k + kb]
        _blas.trsm("R", "L", "T", "N", 1.0, a11, a21)  # L21 = A21 L11⁻ᵀ
        if update == "syrk":
            _blas.syrk("L", "N", -1.0, a21, 1.0, lf[k + kb :, k + kb :])
        elif update == "gemm":
            lower_update_(lf[k + kb :, k + kb :], a21, -1.0, 1.0, panel)
        else:
            raise ValueError(f"unknown trailing update {update!r}")


def lower_update_(c: np.ndarray, a: np.ndarray, alpha: float, beta: float, panel: int) -> None:
    """Lower triangle of ``c ← alpha·a·aᵀ + beta·c`` by column panels (column-major views).

    Each panel of width ``panel``: ``syrk`` on its diagonal block, ``gemm`` below it.
    """
    n = c.shape[0]
    for j in range(0, n, panel):
        jb = min(panel, n - j)
        aj = a[j : j + jb]
        _blas.syrk("L", "N", alpha, aj, beta, c[j : j + jb, j : j + jb])
        if j + jb < n:
            _blas.gemm("N", "T", alpha, a[j + jb :], aj, beta, c[j + jb :, j : j + jb])


def cholesky_flops(n: int) -> float:
    """Floating-point operations of a Cholesky factorization (n³/3, leading term)."""
    return n**3 / 3.0
