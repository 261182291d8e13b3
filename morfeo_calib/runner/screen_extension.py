"""Extending a von Kármán phase screen by one column at a time (Assémat et al. 2006).

The runner's frozen-flow screens (:class:`~morfeo_calib.runner.phase_screens.
FrozenFlowScreen`) keep a fixed n × n buffer and *extrude* it as the wind carries it
over the layer window, so that their memory does not grow with the run length.
Assémat, Wilson & Gendron (Opt. Express 14, 988, 2006): a new column ``z`` (n values,
next to column 0 of the buffer, on the side away from the buffer) is drawn from the
Gaussian law conditioned on a *stencil* ``x`` of existing values,

    z = A·x + B·w,   A = C_zx C_xx⁻¹,   B Bᵀ = C_zz − A C_xz,   w ~ N(0, I),

where the covariances are those of the von Kármán phase, ``C(r) = σ² − D(r)/2``
(:func:`~morfeo_calib.runner.phase_screens.von_karman_structure_function`,
:func:`~morfeo_calib.runner.phase_screens.von_karman_variance`). ``A`` is the conditional
mean, ``B`` the Cholesky factor of the conditional covariance (unique: the realisation
does not depend on an eigenbasis, so it is reproducible to rounding whatever the BLAS).

Stencil (``stencil``): the two columns next to the new one in full, plus sparse columns
at distances 2, 4, 8, … pixels (< n), every ``max(2, j/2)``-th row (and the last), in
the spirit of Fried & Clark (JOSA A 25, 463, 2008): the far points carry the large
scales that two columns alone would forget. With r0 = 1 m, ``A`` does not depend on r0
and ``B`` scales as ``r0^(−5/6)``, so one pair (per buffer side, pixel and L0) serves every
layer (:func:`extrusion_operators`, cached).

Orientation: the operators add a column at the *left* (index −1) of a buffer; adding at
the right, top or bottom uses the same operators on a flipped or transposed view
(stationarity and isotropy of the statistics), so a square buffer follows any wind.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg as sla

from morfeo_calib.runner.von_karman import von_karman_structure_function, von_karman_variance

#: Relative diagonal loading tried, in order, if a covariance is not numerically
#: positive definite (0 first: most are).
_JITTER = (0.0, 1e-12, 1e-10, 1e-8)


def stencil(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) of the stencil in an n × n buffer (module docstring)."""
    if n < 3:
        raise ValueError(f"buffer side {n} too small for the extrusion stencil (≥ 3)")
    rows, cols = [np.arange(n), np.arange(n)], [np.zeros(n, int), np.ones(n, int)]
    j = 2
    while j < n:
        stride = max(2, j // 2)
        r = np.unique(np.r_[np.arange(0, n, stride), n - 1])
        rows.append(r)
        cols.append(np.full(r.size, j))
        j *= 2
    return np.concatenate(rows), np.concatenate(cols)


@dataclass(frozen=True, eq=False)
class ExtrusionOperators:
    """``z = A·x + scale·B·w`` for a phase buffer of side ``n`` (module docstring).

    ``rows``/``cols`` index the stencil ``x`` in the buffer; ``a`` (n, m) is
    dimensionless; ``b`` (n, n) is lower triangular, in rad for r0 = 1 m (multiply by
    ``r0^(−5/6)``, and by λ/2π for OPD)."""

    n: int
    rows: np.ndarray
    cols: np.ndarray
    a: np.ndarray
    b: np.ndarray


def _cholesky(c: np.ndarray, what: str) -> np.ndarray:
    scale = float(np.mean(np.diag(c)))
    for eps in _JITTER:
        try:
            return np.linalg.cholesky(c + eps * scale * np.eye(c.shape[0]))
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError(f"the {what} covariance is not positive definite")


@lru_cache(maxsize=16)
def extrusion_operators(n: int, pixel_m: float, outer_scale_m: float) -> ExtrusionOperators:
    """The conditional-mean and innovation operators (cached, read-only) for a buffer of
    side ``n`` and pixel ``pixel_m`` [m], von Kármán outer scale ``outer_scale_m`` [m],
    r0 = 1 m."""
    rows, cols = stencil(n)
    # Covariance on the integer lattice of offsets (|Δrow|, |Δcol|) ≤ n, then indexed.
    off = np.arange(n + 2, dtype=float)
    lattice = pixel_m * np.hypot(off[:, None], off[None, :])
    cov = von_karman_variance(1.0, outer_scale_m) - 0.5 * von_karman_structure_function(
        lattice, 1.0, outer_scale_m
    )
    zr = np.arange(n)
    zc = np.full(n, -1)

    def c(r1, c1, r2, c2):
        return cov[np.abs(r1[:, None] - r2[None, :]), np.abs(c1[:, None] - c2[None, :])]

    cxx = c(rows, cols, rows, cols)
    czx = c(zr, zc, rows, cols)
    czz = c(zr, zc, zr, zc)
    lx = _cholesky(cxx, "stencil")
    a = sla.cho_solve((lx, True), czx.T).T
    b = _cholesky(czz - a @ czx.T, "conditional")
    for v in (rows, cols, a, b):
        v.setflags(write=False)
    return ExtrusionOperators(n=n, rows=rows, cols=cols, a=a, b=b)


def new_column(
    buffer: np.ndarray, ops: ExtrusionOperators, scale: float, rng: np.random.Generator
) -> np.ndarray:
    """The column next to ``buffer[:, 0]`` (index −1), conditioned on the stencil;
    ``scale`` multiplies the innovation (``r0^(−5/6)``, × λ/2π for OPD)."""
    x = buffer[ops.rows, ops.cols]
    w = rng.standard_normal(ops.n)
    return ops.a @ x + scale * (ops.b @ w)


def oriented(buffer: np.ndarray, side: str) -> np.ndarray:
    """A view of ``buffer`` in which ``side`` ("left", "right", "top", "bottom") is the
    left edge (its own inverse up to the transpose: see :func:`reoriented`)."""
    if side == "left":
        return buffer
    if side == "right":
        return buffer[:, ::-1]
    if side == "top":
        return buffer.T
    if side == "bottom":
        return buffer[::-1, :].T
    raise ValueError(f"unknown side {side!r}")


def reoriented(view: np.ndarray, side: str) -> np.ndarray:
    """Inverse of :func:`oriented`: the buffer of an oriented array."""
    if side == "left":
        return view
    if side == "right":
        return view[:, ::-1]
    if side == "top":
        return view.T
    if side == "bottom":
        return view.T[::-1, :]
    raise ValueError(f"unknown side {side!r}")


def extrude(
    buffer: np.ndarray,
    side: str,
    ops: ExtrusionOperators,
    scale: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """``buffer`` (n × n) moved by one pixel: a new column or row on ``side``, the
    opposite one dropped (a new contiguous array)."""
    v = oriented(buffer, side)
    z = new_column(v, ops, scale, rng)
    out = np.empty_like(v)
    out[:, 0] = z
    out[:, 1:] = v[:, :-1]
    return np.ascontiguousarray(reoriented(out, side))
