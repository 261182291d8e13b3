"""Degraded MMSE command matrices (one or more LGS WFS missing) as exact updates of the
nominal reconstruction.

The nominal reconstructor (:mod:`.mmse`) is ``R = N⁻¹ D̃ᵀ Cn⁻¹`` with
``N = D̃ᵀ Cn⁻¹ D̃ + Cφ⁻¹`` over the stacked, TTF-filtered LGS slopes ``D̃ = F_TTF D``.
Both ``Cn`` (per-WFS noise, whitened by ``W``, ``Wᵀ W = Cn⁻¹``, lower triangular 2×2 per
subaperture) and ``F_TTF`` are block diagonal over the WFS, so losing the WFS of the
slope set ``M`` (keeping ``K``) removes the rows ``M`` of the measurement model and
nothing else: ``N_K = N − D̃_Mᵀ C_M⁻¹ D̃_M``, ``R_K = N_K⁻¹ D̃_Kᵀ C_K⁻¹``.

**Whitened slope-space matrix.** With ``G = W D̃`` the matrix

    B̂ = G N⁻¹ Gᵀ = W (D̃ R) W⁻¹          (m × m, symmetric, eigenvalues in [0, 1))

is computed once per node (``R W⁻¹ = N⁻¹ Gᵀ``). Being symmetric, only its WFS-pair
blocks ``B̂_wv`` with ``w ≥ v`` are formed and stored (:func:`slope_space_blocks`), and
the diagonal blocks only on their lower triangle by column panels: ``n m (m + p)``
flops for panels of width ``p`` dividing the WFS sizes, against ``2 m² n`` for the
general product ``D̃ R``. The rows of one WFS of ``G`` and the columns of one WFS of
``R W⁻¹`` are formed one at a time, so no stacked ``G`` is ever held.

**Woodbury update, in the cheapest order.** Woodbury's identity gives
``R_K = R[:, K] + R[:, M] T`` with ``T = (I − B_MM)⁻¹ B_MK``, ``B = D̃ R = W⁻¹ B̂ W``;
in whitened form ``T = W_M⁻¹ Ŝ⁻¹ B̂_MK W_K`` with ``Ŝ = I − B̂_MM`` symmetric positive
definite (``N ≻ D̃_Mᵀ C_M⁻¹ D̃_M``; its eigenvalues are those of ``I − B_MM``, in
``(0, 1]``). Everything downstream is linear in ``R``: for the nominal ``Q = Π P R``
(r × m, ``PiPR`` of the command matrix)

    Q_K^deg = Q[:, K] + (Y B̂_MK) W_K ,       Y = (Q[:, M] W_M⁻¹) Ŝ⁻¹   (r × |M|)

(:func:`degraded_command`): a Cholesky of ``Ŝ`` (``|M|³/3``), ``r`` right-hand sides
(``2 r |M|²``) — both in the working dtype when ``κ(Ŝ)`` allows, else float64
(:func:`_factor_s`) — and one ``r × |M| × |K|`` product (``2 r |M| |K|``, in the dtype
of ``Q``) — with ``r`` (DM modes) ≪ ``|K|``, cheaper than forming
``T`` (``2 |M|² |K|``). Neither ``T`` nor the ``n × m`` degraded ``R_K`` is formed.

Conditioning: ``N_K = N^{1/2} (I − E) N^{1/2}`` where ``I − E`` has the eigenvalues of
``Ŝ`` and ones, so ``κ(N_K) ≤ κ(N) / λ_min(Ŝ)`` (:func:`update_condition_bound`).

Slopes of one WFS are ordered all x then all y (:mod:`morfeo_calib.sensors.noise`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from morfeo_calib.sensors.noise import SlopeNoise

#: Width of the column panels of the diagonal blocks of B̂ (lower triangle only).
PANEL = 1024
#: Block inverse iteration for λ_min(Ŝ): vectors and iterations.
LAMBDA_BLOCK = 8
LAMBDA_ITERATIONS = 20
#: Largest ``ε κ(Ŝ)`` for which ``Ŝ`` is factored and solved in the working dtype.
SOLVE_ACCURACY = 1e-5

Blocks = Mapping[tuple[int, int], np.ndarray]


# ------------------------------------------------------------------ index helpers


def slope_index(sizes: Sequence[int], present: Sequence[bool]) -> tuple[np.ndarray, np.ndarray]:
    """Indices into the stacked slope vector of the kept and of the missing WFS.

    ``sizes`` are the slope counts of the WFS in stacking order, ``present`` their
    validity. Returns ``(kept, missing)`` as increasing integer arrays.
    """
    if len(sizes) != len(present):
        raise ValueError(f"{len(sizes)} WFS sizes for {len(present)} validity flags")
    edges = np.cumsum([0, *sizes])
    kept: list[np.ndarray] = []
    missing: list[np.ndarray] = []
    for i, ok in enumerate(present):
        (kept if ok else missing).append(np.arange(edges[i], edges[i + 1]))
    if not kept:
        raise ValueError("every WFS is missing: nothing to reconstruct from")
    return _cat(kept), _cat(missing)


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0, dtype=int)


def _offsets(sizes: Sequence[int]) -> np.ndarray:
    return np.cumsum([0, *sizes])


# ------------------------------------------------------------------ whitening, per WFS


def whiten_rows(part: SlopeNoise, a: np.ndarray) -> np.ndarray:
    """``W a`` (rows: the slopes of one WFS, x then y) in place; returns ``a``."""
    n = part.n_subap
    if a.shape[0] != 2 * n:
        raise ValueError(f"{a.shape[0]} rows, the WFS has {2 * n} slopes")
    w11, w21, w22 = (w.astype(a.dtype).reshape(-1, 1) for w in part.whitening())
    x, y = a[:n], a[n:]
    y *= w22
    y += w21 * x
    x *= w11
    return a


def whiten_cols(part: SlopeNoise, a: np.ndarray) -> np.ndarray:
    """``a W`` (columns: the slopes of one WFS) in place; returns ``a``."""
    n = part.n_subap
    if a.shape[1] != 2 * n:
        raise ValueError(f"{a.shape[1]} columns, the WFS has {2 * n} slopes")
    w11, w21, w22 = (w.astype(a.dtype) for w in part.whitening())
    x, y = a[:, :n], a[:, n:]
    x *= w11
    x += y * w21
    y *= w22
    return a


def unwhiten_cols(part: SlopeNoise, a: np.ndarray) -> np.ndarray:
    """``a W⁻¹ = a L`` (``L = chol(C)`` per 2×2 block) in place; returns ``a``."""
    n = part.n_subap
    if a.shape[1] != 2 * n:
        raise ValueError(f"{a.shape[1]} columns, the WFS has {2 * n} slopes")
    l11 = np.sqrt(part.xx)
    l21 = part.xy / l11
    l22 = np.sqrt(part.yy - l21**2)
    x, y = a[:, :n], a[:, n:]
    x *= l11.astype(a.dtype)
    x += y * l21.astype(a.dtype)
    y *= l22.astype(a.dtype)
    return a


# ------------------------------------------------------------------ slope space


def slope_space_blocks(
    g_rows: Callable[[int], np.ndarray],
    r: np.ndarray,
    parts: Sequence[SlopeNoise],
    *,
    panel: int = PANEL,
) -> tuple[dict[tuple[int, int], np.ndarray], float]:
    """The lower WFS-pair blocks ``B̂_wv`` (``w ≥ v``) of ``B̂ = G N⁻¹ Gᵀ`` [1].

    ``g_rows(w)`` returns the TTF-filtered interaction rows ``D̃_w`` of WFS ``w``
    (m_w × n, a new array: it is whitened in place), ``r`` the nominal ``R`` (n × m),
    ``parts`` the noise of each WFS. Blocks are in the dtype of ``r``; the diagonal
    ones are computed on their lower triangle (column panels of width ``panel``) and
    mirrored. Returns the blocks and the multiply-add flops spent
    (= :func:`slope_space_flops`).
    """
    if panel < 1:
        raise ValueError(f"panel must be ≥ 1, got {panel}")
    sizes = [p.n_slopes for p in parts]
    off = _offsets(sizes)
    if r.shape[1] != off[-1]:
        raise ValueError(f"R has {r.shape[1]} slopes, the noise {off[-1]}")
    dt = r.dtype
    n = r.shape[0]
    blocks: dict[tuple[int, int], np.ndarray] = {}
    flops = 0.0
    for w, pw in enumerate(parts):
        g = np.asarray(g_rows(w))
        if g.shape != (sizes[w], n):
            raise ValueError(f"rows of WFS {w}: shape {g.shape}, expected {(sizes[w], n)}")
        g = whiten_rows(pw, g.astype(dt, copy=False))
        for v in range(w):
            # (G_w R_v) W_v⁻¹: the column block of R read in place and the small result
            # unwhitened, rather than a whitened copy of R_v (n × m_v) per pair
            blocks[(w, v)] = unwhiten_cols(parts[v], g @ r[:, off[v] : off[v + 1]])
            flops += 2.0 * sizes[w] * sizes[v] * n
        # the diagonal block on its lower triangle by column panels: the panels mix the x
        # and y columns of a subaperture, so R_w is whitened first (one copy per WFS)
        x = unwhiten_cols(pw, np.array(r[:, off[w] : off[w + 1]], dtype=dt))
        blk = np.empty((sizes[w], sizes[w]), dtype=dt)
        for j in range(0, sizes[w], panel):
            jb = min(panel, sizes[w] - j)
            blk[j:, j : j + jb] = g[j:] @ x[:, j : j + jb]
            flops += 2.0 * (sizes[w] - j) * jb * n
        _mirror_lower_(blk)
        blocks[(w, w)] = blk
        del x, g
    return blocks, flops


def _mirror_lower_(a: np.ndarray, chunk: int = 1024) -> None:
    """Copy the lower triangle of the square ``a`` into its upper triangle, in place."""
    n = a.shape[0]
    for j0 in range(0, n, chunk):
        j1 = min(n, j0 + chunk)
        blk = a[j0:j1, j0:j1]
        iu = np.triu_indices(j1 - j0, 1)
        blk[iu] = blk.T[iu]
        a[j0:j1, j1:] = a[j1:, j0:j1].T


def slope_space_flops(sizes: Sequence[int], n: int, panel: int = PANEL) -> float:
    """Flops of :func:`slope_space_blocks` (``n m (m + p)`` when ``p`` divides every
    WFS size)."""
    total = 0.0
    for w, mw in enumerate(sizes):
        for v in range(w):
            total += 2.0 * mw * sizes[v] * n
        for j in range(0, mw, panel):
            total += 2.0 * (mw - j) * min(panel, mw - j) * n
    return total


def block(blocks: Blocks, i: int, j: int) -> np.ndarray:
    """``B̂_ij`` from the lower blocks (a transposed view above the diagonal)."""
    return blocks[(i, j)] if i >= j else blocks[(j, i)].T


# ------------------------------------------------------------------ one pattern


@dataclass(frozen=True)
class DegradedCommand:
    """``Q_K^deg`` (r × |K|, the kept slopes in stacking order) of one pattern."""

    q: np.ndarray
    kept: np.ndarray
    missing: np.ndarray
    lambda_min: float  # smallest eigenvalue of Ŝ = I − B̂_MM (in (0, 1])
    flops: float


def _lambda_min(factor, n: int, seed: int = 0) -> float:
    """Smallest eigenvalue of the SPD ``Ŝ`` by block inverse (subspace) iteration on its
    Cholesky factor: :data:`LAMBDA_BLOCK` vectors, :data:`LAMBDA_ITERATIONS` solves with
    that many right-hand sides (BLAS-3), then Rayleigh–Ritz; the largest Ritz value of
    ``Ŝ⁻¹`` converges to ``1/λ_min`` from below."""
    k = min(LAMBDA_BLOCK, n)
    dt = factor[0].dtype
    x = np.linalg.qr(np.random.default_rng(seed).standard_normal((n, k)))[0].astype(dt)
    for _ in range(LAMBDA_ITERATIONS):
        x = np.linalg.qr(sla.cho_solve(factor, x, check_finite=False))[0]
    y = sla.cho_solve(factor, x, check_finite=False)
    ritz = np.linalg.eigvalsh(0.5 * (x.T @ y + y.T @ x))
    return 1.0 / float(ritz[-1])


def _factor_s(blocks: Blocks, miss_w: Sequence[int], mo: np.ndarray, dtype) -> tuple:
    """Cholesky factor of ``Ŝ = I − B̂_MM`` and ``λ_min(Ŝ)``, in ``dtype`` when that is
    accurate enough, else in float64.

    A solve with ``Ŝ`` loses ``κ(Ŝ) = 1/λ_min`` in relative accuracy; in float32 that is
    kept when ``ε₃₂ κ ≤`` :data:`SOLVE_ACCURACY` (MORFEO: ``λ_min`` ≈ 0.42 with one LGS
    missing, ≈ 0.2 with two: ``κ ε₃₂`` ≈ 6e-7), otherwise ``Ŝ`` is rebuilt and factored
    in float64 (the factor's dtype says which).
    """
    nm = int(mo[-1])
    for dt in dict.fromkeys([np.dtype(dtype), np.dtype(np.float64)]):
        s = np.empty((nm, nm), dtype=dt)
        for a, i in enumerate(miss_w):
            for b, j in enumerate(miss_w):
                s[mo[a] : mo[a + 1], mo[b] : mo[b + 1]] = -block(blocks, i, j)
        s[np.diag_indices(nm)] += 1.0
        try:
            # Ŝ is symmetric: its C-ordered array read as Fortran order (the transpose
            # view) is Ŝ itself, factored in its upper triangle with no copy (lower=True
            # on the C array makes scipy copy it to Fortran order first)
            factor = sla.cho_factor(s.T, lower=False, overwrite_a=True, check_finite=True)
        except np.linalg.LinAlgError as exc:
            if dt != np.float64:
                continue
            raise ValueError(
                "I − B̂_MM is not positive definite for the missing slopes: "
                "the nominal reconstructor does not describe this pattern"
            ) from exc
        lam = _lambda_min(factor, nm)
        if dt == np.float64 or np.finfo(dt).eps / lam <= SOLVE_ACCURACY:
            return factor, lam
    raise AssertionError("unreachable: the float64 pass returns or raises")


def degraded_command(
    q: np.ndarray,
    blocks: Blocks,
    parts: Sequence[SlopeNoise],
    present: Sequence[bool],
) -> DegradedCommand:
    """``Π P R_K`` of one validity pattern from the nominal ``Q = Π P R`` (r × m).

    ``Q_K^deg = Q[:, K] + (Y B̂_MK) W_K``, ``Y = (Q[:, M] W_M⁻¹) Ŝ⁻¹`` (module
    docstring). Raises ``ValueError`` when ``Ŝ`` is not positive definite (the nominal
    reconstruction does not describe the pattern).
    """
    sizes = [p.n_slopes for p in parts]
    off = _offsets(sizes)
    kept, missing = slope_index(sizes, present)
    if q.shape[1] != off[-1]:
        raise ValueError(f"Q has {q.shape[1]} slopes, the noise {off[-1]}")
    miss_w = [i for i, ok in enumerate(present) if not ok]
    keep_w = [i for i, ok in enumerate(present) if ok]
    if not miss_w:
        return DegradedCommand(np.array(q, copy=True), kept, missing, 1.0, 0.0)
    mo = _offsets([sizes[i] for i in miss_w])  # offsets inside the missing set
    nm = int(mo[-1])
    factor, lam = _factor_s(blocks, miss_w, mo, q.dtype)
    qm = np.empty((q.shape[0], nm), dtype=factor[0].dtype)
    for a, i in enumerate(miss_w):
        qm[:, mo[a] : mo[a + 1]] = q[:, off[i] : off[i + 1]]
        unwhiten_cols(parts[i], qm[:, mo[a] : mo[a + 1]])
    y = sla.cho_solve(factor, qm.T, overwrite_b=True).T.astype(q.dtype)  # Y = Q̂_M Ŝ⁻¹
    del qm, factor
    out = np.empty((q.shape[0], kept.size), dtype=q.dtype)
    ko = _offsets([sizes[j] for j in keep_w])
    for c, j in enumerate(keep_w):
        z = np.zeros((q.shape[0], sizes[j]), dtype=q.dtype)
        for a, i in enumerate(miss_w):
            bij = block(blocks, i, j)
            z += y[:, mo[a] : mo[a + 1]] @ bij.astype(q.dtype, copy=False)
        out[:, ko[c] : ko[c + 1]] = q[:, off[j] : off[j + 1]] + whiten_cols(parts[j], z)
    r = q.shape[0]
    flops = degraded_command_flops(sizes, r, present)
    return DegradedCommand(out, kept, missing, lam, flops)


def degraded_command_flops(sizes: Sequence[int], r: int, present: Sequence[bool]) -> float:
    """Flops of :func:`degraded_command`: Cholesky ``|M|³/3``, ``λ_min`` by block
    inverse iteration ``2 (it + 1) b |M|²`` (``b`` vectors, ``it`` iterations), solve
    ``2 r |M|²``, product ``2 r |M| |K|``."""
    nm = float(sum(s for s, ok in zip(sizes, present, strict=True) if not ok))
    k = float(sum(sizes)) - nm
    if nm == 0:
        return 0.0
    power = 2.0 * (LAMBDA_ITERATIONS + 1) * min(LAMBDA_BLOCK, nm) * nm**2
    return nm**3 / 3.0 + power + 2.0 * r * nm**2 + 2.0 * r * nm * k


def update_condition_bound(nominal_condition: float, lambda_min: float) -> float:
    """Upper bound on ``κ(N_K)``: ``κ(N) / λ_min(Ŝ)``."""
    return float(nominal_condition) / float(lambda_min)
