"""Degraded MMSE reconstructors (one or more LGS WFS missing) as exact updates of the
nominal one.

The nominal reconstructor (:mod:`.mmse`) is ``R = N⁻¹ D̃ᵀ Cn⁻¹`` with
``N = D̃ᵀ Cn⁻¹ D̃ + Cφ⁻¹`` over the stacked, TTF-filtered LGS slopes ``D̃ = F_TTF D``.
Both ``Cn`` (per-WFS noise) and ``F_TTF`` (per-WFS tip-tilt-focus projector) are block
diagonal over the WFS, so losing the WFS of the slope set ``M`` (keeping ``K``) removes
the rows ``M`` of the measurement model and nothing else:

    N_K = N − D̃_Mᵀ C_M⁻¹ D̃_M ,      R_K = N_K⁻¹ D̃_Kᵀ C_K⁻¹ .

Woodbury's identity, written with the *slope-space matrix* ``B = D̃ R`` (slopes →
slopes predicted by the reconstruction, m × m, computed once per node), gives

    R_K = R[:, K] + R[:, M] T ,     T = (I − B_MM)⁻¹ B_MK        (|M| × |K|),

exactly (in exact arithmetic): ``N⁻¹ D̃_Mᵀ = R_M C_M`` and
``(C_M − D̃_M N⁻¹ D̃_Mᵀ)⁻¹ = (I − B_MM)⁻¹ C_M⁻¹``. ``I − B_MM`` is similar to the SPD
``I − C_M^{-1/2} D̃_M N⁻¹ D̃_Mᵀ C_M^{-1/2}``: its eigenvalues are real and in ``(0, 1]``
(``B_MM``'s lie in ``[0, 1)`` because ``N ≻ D̃_Mᵀ C_M⁻¹ D̃_M``), so the small solve is
well posed; it is done in float64 whatever the dtype of ``B``.

Everything downstream is linear in ``R``: for any left factor ``L`` (``Π P``),
``L R_K = (L R)[:, K] + (L R)[:, M] T``, so the degraded command and POLC matrices come
from the nominal ``Q = Π P R`` (r × m) and ``T`` at ``2 r |M| |K|`` flops — the
``n × m`` degraded ``R_K`` itself need never be formed.

Conditioning: ``N_K = N^{1/2} (I − E) N^{1/2}`` where ``I − E`` has the eigenvalues of
``I − B_MM`` and ones, so ``κ(N_K) ≤ κ(N) / λ_min(I − B_MM)``
(:func:`update_condition_bound`).

Costs (m slopes, n layer modes, r DM modes): ``B`` is ``2 m² n`` once per node; each
pattern is an LU of ``|M|`` (``⅔|M|³``), the solve ``2 |M|² |K|`` and ``2 r |M| |K|``
for ``Q`` — against ``n m_K (n + 2 m_K) + n³/3`` for the direct solve.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


def slope_space_matrix(d_filtered: np.ndarray, r: np.ndarray, *, block: int = 4096) -> np.ndarray:
    """``B = D̃ R`` (m × m) [rad/rad], in the dtype of ``r``, by row blocks of ``D̃``."""
    d = np.asarray(d_filtered)
    if d.shape[1] != r.shape[0] or d.shape[0] != r.shape[1]:
        raise ValueError(f"D̃ is {d.shape}, R is {r.shape}: expected D̃ (m × n), R (n × m)")
    out = np.empty((d.shape[0], d.shape[0]), dtype=r.dtype)
    for i in range(0, d.shape[0], block):
        np.matmul(d[i : i + block].astype(r.dtype, copy=False), r, out=out[i : i + block])
    return out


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


@dataclass(frozen=True)
class PatternUpdate:
    """The update of one validity pattern: ``R_K = R[:, kept] + R[:, missing] @ t``."""

    kept: np.ndarray
    missing: np.ndarray
    t: np.ndarray  # (|M|, |K|), float64
    lambda_min: float  # smallest eigenvalue of I − B_MM (in (0, 1])

    def apply(self, left_r: np.ndarray) -> np.ndarray:
        """``(L R)_K`` from the nominal ``L R`` (rows: anything, columns: all slopes)."""
        lr = np.asarray(left_r)
        out = np.array(lr[:, self.kept], copy=True)
        if self.missing.size:
            out += (lr[:, self.missing] @ self.t.astype(lr.dtype, copy=False)).astype(out.dtype)
        return out


def _lambda_min(lu, n: int, iterations: int = 60, seed: int = 0) -> float:
    """Smallest eigenvalue of ``S = I − B_MM`` by inverse power iteration on its LU.

    The eigenvalues of ``S`` are real and positive (see the module docstring), so the
    dominant eigenvalue of ``S⁻¹`` is ``1/λ_min``; the Rayleigh-like ratio ``‖S⁻¹x‖/‖x‖``
    converges to it from below.
    """
    x = np.random.default_rng(seed).standard_normal(n)
    x /= np.linalg.norm(x)
    est = 0.0
    for _ in range(iterations):
        y = sla.lu_solve(lu, x)
        est = float(np.linalg.norm(y))
        x = y / est
    return 1.0 / est


def pattern_update(b: np.ndarray, kept: np.ndarray, missing: np.ndarray) -> PatternUpdate:
    """``T = (I − B_MM)⁻¹ B_MK`` for one pattern (float64 LU with partial pivoting)."""
    kept = np.asarray(kept, dtype=int)
    missing = np.asarray(missing, dtype=int)
    if missing.size == 0:
        return PatternUpdate(kept, missing, np.zeros((0, kept.size)), 1.0)
    s = -np.asarray(b[np.ix_(missing, missing)], dtype=np.float64)
    s[np.diag_indices_from(s)] += 1.0
    lu = sla.lu_factor(s, check_finite=True)
    rhs = np.asarray(b[np.ix_(missing, kept)], dtype=np.float64)
    t = sla.lu_solve(lu, rhs)
    lam = _lambda_min(lu, missing.size)
    if not np.isfinite(t).all() or lam <= 0.0:
        raise ValueError(
            f"I − B_MM is singular for the missing slopes (λ_min {lam:.3g}): "
            "the nominal reconstructor does not describe this pattern"
        )
    return PatternUpdate(kept, missing, t, lam)


def update_condition_bound(nominal_condition: float, update: PatternUpdate) -> float:
    """Upper bound on ``κ(N_K)``: ``κ(N) / λ_min(I − B_MM)``."""
    return float(nominal_condition) / update.lambda_min


def update_flops(m: int, n: int, r: int, n_missing: int) -> dict[str, float]:
    """FLOPs of the update path for one pattern (``B`` counted once per node apart)."""
    k = m - n_missing
    return {
        "lu": 2.0 / 3.0 * n_missing**3,
        "solve": 2.0 * n_missing**2 * k,
        "product": 2.0 * r * n_missing * k,
    }


def slope_space_flops(m: int, n: int) -> float:
    """FLOPs of ``B = D̃ R`` (once per node)."""
    return 2.0 * m * m * n
