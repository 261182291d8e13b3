"""The gate's checks of the degraded command matrices (LGS validity patterns, issue 29).

The ``degraded_command_matrix`` stage stores, per LGS validity pattern with one or two
LGS missing, a ``command_matrix`` product (condition ``lgs_validity``): ``Mc_K`` at the
full slope width with zero columns for the missing WFS, and its POLC matrix ``H``. The
real-time computer loads it when those LGS are lost. Every such product stored at the
gate's node is judged here, pattern by pattern (``<p>``: the pattern label of
:func:`~morfeo_calib.runner.pattern_checks.pattern_label`, e.g. ``011111`` for LGS 1
lost), with names ``degraded_<p>_<check>``:

Algebraic, against the product's own factors (its recorded inputs):

* ``degraded_<p>_factors``: ``Mc_K`` against the exact update of its recorded inputs —
  the nominal ``Q = Π P R`` (``command_matrix``/``PiPR``), the whitened slope-space
  matrix ``B̂ = W D̃ R W⁻¹`` (``slope_space_matrix``), the TTF basis ``U``
  (``ttf_filter``) and the noise whitening ``W`` of the configuration at the node:
  losing the slopes ``M`` of the MMSE ``R = N⁻¹ D̃ᵀ Cn⁻¹`` leaves
  ``R_K = R[:, K] + R[:, M] (I − B_MM)⁻¹ B_MK`` (Woodbury; ``B = D̃ R = W⁻¹ B̂ W``), so
  ``Mc_K = (Q[:, K] + Q[:, M] W_M⁻¹ Ŝ⁻¹ B̂_MK W_K) F_K`` with ``Ŝ = I − B̂_MM`` and
  ``F_K = I − U_K U_Kᵀ``. Evaluated on :data:`N_PROBES` Gaussian probe vectors ``Z``
  (a Freivalds check: ``‖Mc Z − Mc_K^expected Z‖_F / ‖Mc_K^expected Z‖_F``, an unbiased
  estimate of the relative Frobenius error; no ``r × m`` product is formed, the cost is
  the Cholesky of ``Ŝ``, ``|M|³/3``) — ≤ 1e-6 (1e-4 for float32 products). A matrix of
  another pattern, the nominal ``Mc``, a sign flip of any block: O(1).
* ``degraded_<p>_polc_h_consistent``: ``‖H − (I − Mc_K D_DM)‖_F / ‖Mc_K D_DM‖_F`` with the
  node's ``polc`` ``D_DM`` — ≤ 1e-6.

Against the runner's own model with those LGS missing (:mod:`~morfeo_calib.runner.
mmse_reference`: its statistics with the missing WFS's slopes removed):

* ``degraded_<p>_missing_wfs_weight``: ``‖Mc[:, M]‖_F / ‖Mc‖_F`` — the matrix must be
  blind to the WFS that deliver nothing (zero weight, exactly: ≤ 1e-12). Another
  pattern's matrix or the nominal ``Mc`` under this key: ≈ 0.3 – 0.6.
* ``degraded_<p>_ttf_blind``: the largest ``‖Mc a‖ / (‖Mc‖₂ ‖a‖)`` over the runner's own
  tip, tilt and focus signatures ``a`` of the *valid* LGS (as ``mc_ttf_blind_<LGS>``) —
  ≤ 5e-3.
* ``degraded_<p>_model_residual_ratio``: the expected tip-tilt-removed field residual of
  the products' static reconstructor ``M2C·Mc_K`` under the runner's statistics of the
  valid LGS only, over that of the runner's MMSE optimum for the same pattern (in the
  same modes, blind to the valid LGS's tip/tilt/focus;
  :func:`~morfeo_calib.runner.gate.reference_model_ratio` on the pattern's sensors) —
  deterministic, no seed spread. Threshold :attr:`DegradedThresholds.max_model_ratio`
  (numbers in :mod:`~morfeo_calib.runner.gate`).

The closed loop of each selected pattern (those WFSs inhibited) is
:mod:`~morfeo_calib.runner.degraded_loop`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla

from morfeo_calib.runner.algebraic_checks import (
    polc_h_error,
    runner_ttf_signatures,
    spectral_norm,
    ttf_leak,
)
from morfeo_calib.runner.checks import GateCheck, check
from morfeo_calib.runner.pattern_checks import pattern_label

#: Gaussian probe vectors of the factor check (its relative error estimate spreads by
#: about ``√(2/N_PROBES)`` of itself: 0.5 for 8 — immaterial against 1e-6 vs O(1)).
N_PROBES = 8
#: The selections of patterns run in closed loop (``validation.degraded_patterns``;
#: :func:`~morfeo_calib.runner.degraded_loop.looped_patterns`).
SELECTIONS = ("rotate", "one_missing", "all", "none")


@dataclass(frozen=True)
class DegradedThresholds:
    """Limits of the ``degraded_<p>_*`` checks (module docstring; the model ratio's and
    the closed loop's numbers are in :mod:`~morfeo_calib.runner.gate`)."""

    max_factor_error: float = 1e-6
    max_factor_error_float32: float = 1e-4
    max_h_error: float = 1e-6
    max_missing_weight: float = 1e-12
    max_ttf_leak: float = 5e-3
    max_model_ratio: float = 1.355
    max_model_ratio_two_missing: float = 1.55

    def model_ratio_limit(self, n_missing: int) -> float:
        """The model-ratio limit of a pattern with ``n_missing`` LGS lost."""
        return self.max_model_ratio if n_missing <= 1 else self.max_model_ratio_two_missing


@dataclass(frozen=True, eq=False)
class DegradedMatrix:
    """One stored degraded command matrix: its pattern (True: LGS valid), store key,
    ``Mc`` (n_modes, n_lgs_slopes) [m/rad], ``H`` and the keys of its recorded inputs."""

    pattern: tuple[bool, ...]
    key: str
    mc: np.ndarray
    h: np.ndarray | None
    inputs: dict[str, str]

    @property
    def label(self) -> str:
        return pattern_label(self.pattern)

    @property
    def n_missing(self) -> int:
        return sum(not v for v in self.pattern)


def stored_patterns(cfg, store, elevation_deg: float, node: dict | None = None) -> list:
    """``[(pattern, key)]`` of the degraded command matrices the pipeline plans for
    ``cfg`` at this node and the store holds (the build's manifest first, else the
    plan: :class:`~morfeo_calib.runner.loop_products.ProductKeys`), in the plan's order
    (one LGS missing first)."""
    from morfeo_calib.products.canonical import canonical_json
    from morfeo_calib.runner.loop_products import ProductKeys
    from morfeo_calib.tomography.stage import lgs_patterns

    planned = ProductKeys(cfg, store, float(elevation_deg), node)
    out = []
    for conds in lgs_patterns(cfg):
        pattern = tuple(bool(v) for v in conds["lgs_validity"])
        c = {"elevation_deg": float(elevation_deg), **(node or {}), "lgs_validity": list(pattern)}
        key = planned.get(("command_matrix", canonical_json(c)))
        if key is not None and store.has(key):
            out.append((pattern, key))
    return out


def read_degraded(store, pattern, key: str) -> DegradedMatrix:
    """The stored product ``key`` as a :class:`DegradedMatrix`."""
    from morfeo_calib.runner.algebraic_checks import _array

    prod = store.read(key)
    h = _array(prod, "command_matrix", "H") if "H" in prod.datasets else None
    mc = _array(prod, "command_matrix", "Mc", stored_dtype=True)  # float32 at full scale
    return DegradedMatrix(tuple(pattern), key, mc, h, dict(prod.inputs))


# --------------------------------------------------------------------------- factors


def slope_offsets(sizes) -> np.ndarray:
    return np.cumsum([0, *[int(s) for s in sizes]])


def _rows_of(off, wfs) -> np.ndarray:
    parts = [np.arange(off[w], off[w + 1]) for w in wfs]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=int)


def whitening_matrix(parts, wfs) -> np.ndarray:
    """Dense block-diagonal ``W`` (lower triangular 2 × 2 per subaperture, ``Wᵀ W =
    Cn⁻¹``; slopes of one WFS all x then all y) of the WFS indices ``wfs``."""
    blocks = []
    for w in wfs:
        w11, w21, w22 = parts[w].whitening()
        n = w11.size
        b = np.zeros((2 * n, 2 * n))
        i = np.arange(n)
        b[i, i], b[n + i, i], b[n + i, n + i] = w11, w21, w22
        blocks.append(b)
    return sla.block_diag(*blocks) if blocks else np.zeros((0, 0))


def slope_space_block(blocks: dict, rows, cols, sizes) -> np.ndarray:
    """``B̂[rows WFS, cols WFS]`` assembled from the stored lower blocks ``{(w, v): B̂_wv}``
    (``w ≥ v``; ``B̂_vw = B̂_wvᵀ``)."""
    out = []
    for w in rows:
        line = []
        for v in cols:
            b = blocks[(w, v)] if w >= v else blocks[(v, w)].T
            line.append(np.asarray(b, dtype=float))
        out.append(np.hstack(line) if line else np.zeros((int(sizes[w]), 0)))
    return np.vstack(out)


def degraded_factor_error(
    mc: np.ndarray,
    q: np.ndarray,
    blocks: dict,
    noise_parts,
    u: np.ndarray,
    sizes,
    pattern,
    n_probes: int = N_PROBES,
    seed: int = 0,
) -> float:
    """The Freivalds estimate of ``‖Mc − Mc_K‖_F / ‖Mc_K‖_F`` (module docstring):
    ``mc`` the stored matrix (full width), ``q`` the nominal ``Π P R`` (n_modes,
    n_slopes), ``blocks`` the stored lower blocks of ``B̂`` (those of the missing WFS
    suffice), ``noise_parts`` the per-WFS :class:`~morfeo_calib.sensors.noise.SlopeNoise`,
    ``u`` the TTF basis (n_slopes, 3 per LGS), ``sizes`` the slopes per LGS WFS."""
    off = slope_offsets(sizes)
    kept = [w for w, ok in enumerate(pattern) if ok]
    lost = [w for w, ok in enumerate(pattern) if not ok]
    k_rows, m_rows = _rows_of(off, kept), _rows_of(off, lost)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((int(off[-1]), int(n_probes)))
    y = z[k_rows].copy()  # F_K z_K, WFS by WFS (F_TTF is block diagonal over the WFS)
    at = 0
    for w in kept:
        n = int(sizes[w])
        uw = np.asarray(u[off[w] : off[w + 1], 3 * w : 3 * w + 3], dtype=float)
        y[at : at + n] -= uw @ (uw.T @ y[at : at + n])
        at += n
    v = np.zeros_like(z)  # Q_K F_K z = Q v: v_K = F_K z_K, v_M = W_M⁻¹ Ŝ⁻¹ B̂_MK W_K F_K z_K
    v[k_rows] = y
    if lost:
        s_hat = np.eye(m_rows.size) - slope_space_block(blocks, lost, lost, sizes)
        g = slope_space_block(blocks, lost, kept, sizes) @ (whitening_matrix(noise_parts, kept) @ y)
        t = sla.cho_solve(sla.cho_factor(s_hat, lower=True), g)
        v[m_rows] = sla.solve_triangular(whitening_matrix(noise_parts, lost), t, lower=True)
    # one pass over Q and Mc in their stored precision (no copy of either)
    expected = np.asarray(q @ v.astype(q.dtype, copy=False), dtype=float)
    got = np.asarray(mc @ z.astype(mc.dtype, copy=False), dtype=float)
    scale = float(np.linalg.norm(expected))
    if not (scale > 0 and math.isfinite(scale)):
        return math.inf
    return float(np.linalg.norm(got - expected)) / scale


def missing_weight(mc: np.ndarray, sizes, pattern) -> float:
    """``‖Mc[:, M]‖_F / ‖Mc‖_F`` over the slopes ``M`` of the missing WFS."""
    off = slope_offsets(sizes)
    m_rows = _rows_of(off, [w for w, ok in enumerate(pattern) if not ok])
    total = float(np.linalg.norm(mc))
    if not (total > 0 and math.isfinite(total)):
        return math.inf
    return float(np.linalg.norm(mc[:, m_rows])) / total


# --------------------------------------------------------------------------- runner


def pattern_statistics(stats, sizes, pattern):
    """The runner's :class:`~morfeo_calib.runner.mmse_reference.RunnerStatistics` with
    the missing WFS's slopes removed (rows/columns of ``css``, columns of ``k``, their
    TT/focus signatures), and the kept slope indices."""
    off = slope_offsets(sizes)
    kept = [w for w, ok in enumerate(pattern) if ok]
    rows = _rows_of(off, kept)
    cols = np.concatenate([np.arange(3 * w, 3 * w + 3) for w in kept])
    st = replace(
        stats,
        css=stats.css[np.ix_(rows, rows)],
        k=stats.k[:, rows],
        ttf=stats.ttf[np.ix_(rows, cols)],
    )
    return st, rows


def pattern_model_ratio(stats, mc: np.ndarray, sizes, pattern):
    """The model check of one pattern: ``(ratio, products_nm, optimum_nm, R*)`` from the
    runner's statistics in the products' modes (``stats``:
    :func:`~morfeo_calib.runner.mmse_reference.modal_statistics`), with ``R*`` the
    runner's modal MMSE of the pattern at the full slope width (zero columns for the
    missing WFS), for its paired closed loop."""
    from morfeo_calib.runner.mmse_reference import expected_residual, mmse_reconstructor

    st, rows = pattern_statistics(stats, sizes, pattern)
    r_opt = mmse_reconstructor(st)
    opt = expected_residual(st, r_opt)
    prod = expected_residual(st, np.asarray(mc[:, rows], dtype=float))
    full = np.zeros((r_opt.shape[0], mc.shape[1]))
    full[:, rows] = r_opt
    ratio = prod / opt if opt > 0 else math.inf
    return ratio, prod / 1e-9, opt / 1e-9, full


def ttf_blind(pm, mc: np.ndarray, lgs: list[str], pattern) -> float:
    """Largest TT/focus leak (:func:`~morfeo_calib.runner.algebraic_checks.ttf_leak`) of
    ``mc`` over the runner's signatures of the pattern's valid LGS."""
    rows = np.concatenate([np.arange(pm.slope_slices[w].start, pm.slope_slices[w].stop)
                           for w in lgs])  # fmt: skip
    n2 = spectral_norm(np.asarray(mc, dtype=float))
    return max(
        ttf_leak(mc, runner_ttf_signatures(pm, w)[rows], n2)
        for w, ok in zip(lgs, pattern, strict=True)
        if ok
    )


def pattern_algebraic_checks(
    dm: DegradedMatrix,
    *,
    q: np.ndarray,
    blocks: dict,
    noise_parts,
    u: np.ndarray,
    sizes,
    d_dm: np.ndarray | None,
    polc_key: str | None,
    pm,
    lgs: list[str],
    stats,
    modal_key: str | None,
    th: DegradedThresholds,
) -> tuple[tuple[GateCheck, ...], dict, np.ndarray | None]:
    """The ``degraded_<p>_*`` algebraic and model checks of one stored matrix (module
    docstring), its figures, and the runner's optimum ``R*`` of the pattern (``stats``
    ``None``: no model check, no ``R*``)."""
    name = f"degraded_{dm.label}"
    own = (dm.key,)
    tol = th.max_factor_error
    if np.asarray(dm.mc).dtype == np.float32:
        tol = max(tol, th.max_factor_error_float32)
    factor_keys = (dm.key, *(dm.inputs.get(n) for n in
                             ("command_matrix", "slope_space_matrix", "ttf_filter")))  # fmt: skip
    err = degraded_factor_error(dm.mc, q, blocks, noise_parts, u, sizes, dm.pattern)
    out = [
        check(f"{name}_factors", err, tol, "<=", products=factor_keys),
        check(f"{name}_missing_wfs_weight", missing_weight(dm.mc, sizes, dm.pattern),
              th.max_missing_weight, "<=", products=own),
    ]  # fmt: skip
    if dm.h is not None and d_dm is not None:
        h_err = polc_h_error(dm.h, np.asarray(dm.mc, dtype=float), d_dm)
        out.append(check(f"{name}_polc_h_consistent", h_err, th.max_h_error, "<=",
                         products=(dm.key, polc_key)))  # fmt: skip
    out.append(check(f"{name}_ttf_blind", ttf_blind(pm, dm.mc, lgs, dm.pattern),
                     th.max_ttf_leak, "<=", products=own))  # fmt: skip
    figures: dict = {"key": dm.key, "missing": dm.n_missing, "factor_error": err}
    r_opt = None
    if stats is not None:  # the runner's statistics (validation.paired_reference)
        ratio, prod_nm, opt_nm, r_opt = pattern_model_ratio(stats, dm.mc, sizes, dm.pattern)
        out.append(check(f"{name}_model_residual_ratio", ratio,
                         th.model_ratio_limit(dm.n_missing), "<=",
                         products=(dm.key, modal_key)))  # fmt: skip
        figures.update(model_residual_nm=prod_nm, model_optimum_nm=opt_nm)
    return tuple(out), figures, r_opt
