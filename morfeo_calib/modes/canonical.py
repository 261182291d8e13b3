"""Canonical eigenbases: one basis per eigen-decomposition, whatever the rounding.

An eigen-decomposition fixes each eigenvector only up to its sign, and the vectors of a
degenerate (or numerically degenerate) eigenvalue only up to a rotation inside their
subspace. LAPACK's choice depends on rounding, hence on the BLAS thread count and the
machine: the same configuration would give products that differ by sign flips and
rotations inside degenerate pairs (on a square actuator grid the modes of odd azimuthal
order come in exactly degenerate pairs). This module fixes both.

**Clusters.** Eigenvalues sorted in decreasing order; consecutive values whose gap is at
most ``rtol × max(|λ_i|, |λ_{i+1}|)`` (plus ``atol × max |λ|``) are one cluster. On
mini's KL bases the exactly degenerate pairs differ by ≤ 1e-14 relative and the
distinct eigenvalues by ≥ 7e-5 relative, so the default ``rtol = 1e-8`` separates them
with margin on both sides.

**Convention (alignment to fixed reference vectors).** Let ``V`` (n × k) be the vectors of
one cluster, orthonormal in some metric, and ``R`` (n × k) fixed reference vectors (by
default :func:`reference_vectors`: deterministic pseudo-random ±½ values from an integer
hash of (row, column), identical on every machine). With the QR decomposition
``(RᵀV)ᵀ = Q T`` (``T`` upper triangular with a positive diagonal) the canonical basis is
``V Q``: then ``Rᵀ (V Q) = Tᵀ`` is lower triangular with a positive diagonal. Any other
orthonormal basis ``V U`` of the same subspace gives the same result (``Q → Uᵀ Q``), so
the basis depends only on the subspace and on ``R``; for ``k = 1`` it is the sign
convention ``⟨r, v⟩ > 0``. ``Q`` is orthogonal, so orthonormality (in any metric) and the
diagonal form inside a degenerate cluster are kept.
"""

from __future__ import annotations

import numpy as np

#: Default relative tolerance between eigenvalues of one cluster.
CLUSTER_RTOL = 1e-8

_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 (exact integer arithmetic, wrap-around)."""
    with np.errstate(over="ignore"):
        z = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK
        return z ^ (z >> np.uint64(31))


def reference_vectors(n: int, columns: np.ndarray | range | list[int]) -> np.ndarray:
    """Fixed reference vectors (n × len(columns)), values in [−½, ½): a deterministic hash
    of (row, column index), the same on every machine and thread count."""
    rows = np.arange(n, dtype=np.uint64)[:, None]
    cols = np.asarray(list(columns), dtype=np.uint64)[None, :]
    h = _splitmix64(rows * np.uint64(0x100000001B3) ^ _splitmix64(cols + np.uint64(1)))
    return (h >> np.uint64(11)).astype(float) / float(2**53) - 0.5


def clusters(values: np.ndarray, rtol: float = CLUSTER_RTOL, atol: float = 0.0) -> list[slice]:
    """Slices of consecutive (sorted) eigenvalues that are equal within the tolerance."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return []
    scale = float(np.max(np.abs(v)))
    out, start = [], 0
    for i in range(1, v.size):
        tol = rtol * max(abs(v[i - 1]), abs(v[i])) + atol * scale
        if abs(v[i] - v[i - 1]) > tol:
            out.append(slice(start, i))
            start = i
    out.append(slice(start, v.size))
    return out


def align(vectors: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The canonical basis ``V Q`` of span(``vectors``) for ``reference`` (module
    docstring); ``vectors`` and ``reference`` are (n × k)."""
    v = np.asarray(vectors, dtype=float)
    b = np.asarray(reference, dtype=float).T @ v  # k × k
    q, t = np.linalg.qr(b.T)
    s = np.sign(np.diag(t))
    s[s == 0] = 1.0
    return v @ (q * s[None, :])


def canonical_eigenvectors(
    values: np.ndarray,
    vectors: np.ndarray,
    *,
    rtol: float = CLUSTER_RTOL,
    atol: float = 0.0,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """``vectors`` (n × m, column ``i`` the eigenvector of ``values[i]``, values sorted)
    with every cluster replaced by its canonical basis (module docstring). ``reference``
    (n × m) defaults to :func:`reference_vectors` (column ``i`` for eigenvector ``i``)."""
    vec = np.array(vectors, dtype=float, copy=True)
    ref = reference_vectors(vec.shape[0], range(vec.shape[1])) if reference is None else reference
    for sl in clusters(values, rtol, atol):
        vec[:, sl] = align(vec[:, sl], ref[:, sl])
    return vec
