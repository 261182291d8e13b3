"""In-place BLAS-3 and LAPACK calls on strided sub-blocks of column-major arrays.

SciPy's ``scipy.linalg.blas`` wrappers copy any operand that is not contiguous, so an
update of a sub-block of a 5 GB matrix would copy it. The functions here call the
same BLAS/LAPACK that SciPy links (``scipy.linalg.cython_blas`` / ``cython_lapack``
function pointers through :mod:`ctypes`) with an explicit leading dimension, so that
views such as ``a[k:, k:]`` of a Fortran-ordered array are updated in place.

Operands are 2-D NumPy views in **column-major** layout: unit stride along axis 0 and a
column stride ``lda ≥ rows`` (any slice ``a[i0:i1, j0:j1]`` of a Fortran-ordered array,
or the transpose ``c.T`` of a C-ordered array). All operands of one call share one dtype,
float32 or float64. Dimensions must fit a 32-bit int (SciPy's LP64 BLAS). ctypes releases
the GIL during the call.
"""

from __future__ import annotations

import builtins
import ctypes
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import cython_blas, cython_lapack

if TYPE_CHECKING:
    from _ctypes import CFuncPtr

_get_name = ctypes.pythonapi.PyCapsule_GetName
_get_name.restype = ctypes.c_char_p
_get_name.argtypes = [ctypes.py_object]
_get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_get_pointer.restype = ctypes.c_void_p
_get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]

_NARGS = {"gemm": 13, "syrk": 10, "trsm": 11, "potrf": 5, "pocon": 9}
_FUNCS: dict[str, CFuncPtr] = {}
_INT_MAX = 2**31 - 1


def _fn(kind: str, dtype: np.dtype):
    prefix = {np.dtype(np.float32): "s", np.dtype(np.float64): "d"}.get(np.dtype(dtype))
    if prefix is None:
        raise TypeError(f"BLAS calls need float32 or float64, got {dtype}")
    name = prefix + kind
    f = _FUNCS.get(name)
    if f is None:
        module = cython_lapack if kind in ("potrf", "pocon") else cython_blas
        cap = module.__pyx_capi__[name]
        ptr = _get_pointer(cap, _get_name(cap))
        f = ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * _NARGS[kind]))(ptr)
        _FUNCS[name] = f
    return f


class _Args:
    """Keeps the ctypes scalars alive for the duration of one call."""

    def __init__(self, dtype: np.dtype):
        self._keep: list = []
        self._real = ctypes.c_float if np.dtype(dtype) == np.float32 else ctypes.c_double

    def _ref(self, obj) -> int:
        self._keep.append(obj)
        return ctypes.addressof(obj)

    def char(self, c: str) -> int:
        return self._ref(ctypes.c_char(c.encode()))

    def int(self, v: int) -> int:
        if not 0 <= v <= _INT_MAX:
            raise ValueError(f"dimension {v} does not fit a 32-bit BLAS int")
        return self._ref(ctypes.c_int(int(v)))

    def real(self, v: float) -> builtins.int:  # `int` here is the method above
        return self._ref(self._real(v))


def leading_dimension(a: np.ndarray) -> int:
    """The column stride (in elements) of a column-major 2-D view; raises otherwise."""
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D array, got {a.ndim}-D")
    m, n = a.shape
    isz = a.itemsize
    if m > 1 and a.strides[0] != isz:
        raise ValueError("operand is not column-major (axis 0 must have unit stride)")
    if n <= 1:
        return max(1, m)
    s1 = a.strides[1]
    if s1 <= 0 or s1 % isz or s1 // isz < max(1, m):
        raise ValueError("operand is not column-major (bad column stride)")
    return s1 // isz


def _check(dtype, *arrays: np.ndarray) -> None:
    for a in arrays:
        if a.dtype != dtype:
            raise TypeError(f"mixed dtypes in one BLAS call: {a.dtype} and {dtype}")


def _writeable(a: np.ndarray) -> None:
    if not a.flags.writeable:
        raise ValueError("output operand is read-only")


def gemm(transa: str, transb: str, alpha: float, a, b, beta: float, c) -> None:
    """``c ← alpha·op(a)·op(b) + beta·c`` in place (``op`` = identity ``N`` or ``T``)."""
    _check(c.dtype, a, b)
    _writeable(c)
    m, n = c.shape
    k = a.shape[1] if transa == "N" else a.shape[0]
    am = a.shape[0] if transa == "N" else a.shape[1]
    bk, bn = b.shape if transb == "N" else b.shape[::-1]
    if am != m or bk != k or bn != n:
        raise ValueError(f"gemm shapes: op(a) {am}x{k}, op(b) {bk}x{bn}, c {m}x{n}")
    if m == 0 or n == 0:
        return
    if k == 0:
        c *= beta
        return
    p = _Args(c.dtype)
    _fn("gemm", c.dtype)(
        p.char(transa),
        p.char(transb),
        p.int(m),
        p.int(n),
        p.int(k),
        p.real(alpha),
        a.ctypes.data,
        p.int(leading_dimension(a)),
        b.ctypes.data,
        p.int(leading_dimension(b)),
        p.real(beta),
        c.ctypes.data,
        p.int(leading_dimension(c)),
    )


def syrk(uplo: str, trans: str, alpha: float, a, beta: float, c) -> None:
    """``c ← alpha·a·aᵀ + beta·c`` (``trans='N'``) or ``alpha·aᵀ·a + beta·c`` (``'T'``).

    Only the ``uplo`` triangle (``'L'`` or ``'U'``) of ``c`` is referenced and updated.
    """
    _check(c.dtype, a)
    _writeable(c)
    n = c.shape[0]
    if c.shape[1] != n:
        raise ValueError("syrk output must be square")
    an, k = a.shape if trans == "N" else a.shape[::-1]
    if an != n:
        raise ValueError(f"syrk shapes: a gives {an}, c is {n}x{n}")
    if n == 0:
        return
    p = _Args(c.dtype)
    _fn("syrk", c.dtype)(
        p.char(uplo),
        p.char(trans),
        p.int(n),
        p.int(k),
        p.real(alpha),
        a.ctypes.data,
        p.int(leading_dimension(a)),
        p.real(beta),
        c.ctypes.data,
        p.int(leading_dimension(c)),
    )


def trsm(side: str, uplo: str, transa: str, diag: str, alpha: float, a, b) -> None:
    """Triangular solve in place: ``b ← alpha·op(a)⁻¹·b`` (``side='L'``) or ``b·op(a)⁻¹``."""
    _check(b.dtype, a)
    _writeable(b)
    m, n = b.shape
    na = m if side == "L" else n
    if a.shape != (na, na):
        raise ValueError(f"trsm: triangular operand {a.shape}, expected {(na, na)}")
    if m == 0 or n == 0:
        return
    p = _Args(b.dtype)
    _fn("trsm", b.dtype)(
        p.char(side),
        p.char(uplo),
        p.char(transa),
        p.char(diag),
        p.int(m),
        p.int(n),
        p.real(alpha),
        a.ctypes.data,
        p.int(leading_dimension(a)),
        b.ctypes.data,
        p.int(leading_dimension(b)),
    )


def potrf(uplo: str, a) -> int:
    """Cholesky factorization of the ``uplo`` triangle of ``a`` in place; LAPACK ``info``."""
    _writeable(a)
    n = a.shape[0]
    if a.shape[1] != n:
        raise ValueError("potrf needs a square matrix")
    if n == 0:
        return 0
    p = _Args(a.dtype)
    info = ctypes.c_int(0)
    _fn("potrf", a.dtype)(
        p.char(uplo),
        p.int(n),
        a.ctypes.data,
        p.int(leading_dimension(a)),
        ctypes.addressof(info),
    )
    return int(info.value)


def pocon(uplo: str, a, anorm: float) -> float:
    """Reciprocal 1-norm condition estimate from a Cholesky factor (LAPACK ``?pocon``)."""
    n = a.shape[0]
    if n == 0:
        return 1.0
    p = _Args(a.dtype)
    rcond = (ctypes.c_float if a.dtype == np.float32 else ctypes.c_double)(0.0)
    work = np.empty(3 * n, dtype=a.dtype)
    iwork = np.empty(n, dtype=np.intc)
    info = ctypes.c_int(0)
    _fn("pocon", a.dtype)(
        p.char(uplo),
        p.int(n),
        a.ctypes.data,
        p.int(leading_dimension(a)),
        p.real(anorm),
        ctypes.addressof(rcond),
        work.ctypes.data,
        iwork.ctypes.data,
        ctypes.addressof(info),
    )
    if info.value:
        raise ValueError(f"?pocon failed with info={info.value}")
    return float(rcond.value)
