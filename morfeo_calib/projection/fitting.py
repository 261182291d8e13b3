"""Projection ``P`` of reconstructed layer modes onto DM modes (Fusco et al. 2001).

For each direction ``d`` with weight ``w_d`` (seed Table 4), two matrices map mode
amplitudes to phase samples [m of OPD] on the pupil as seen in that direction:
``A_d`` (n_pix × n_layer_modes) for the layers and ``B_d`` (n_pix × n_dm_modes) for the
DMs (the geometry — footprints, shifts, cone — lives in how they are built, not here).
``P[dm_command, layer_mode]`` minimises the weighted residual over the directions

    Σ_d w_d ‖ Π₀ (A_d x − B_d P x) ‖²_{W_d}

for every layer vector ``x``, where ``W_d`` are per-pixel weights (pupil transmission)
and ``Π₀`` removes the ``W_d``-weighted mean (piston, invisible to the science) when
``remove_piston`` is true. With ``M = Σ w_d B̃_dᵀ W_d B̃_d`` and
``C = Σ w_d B̃_dᵀ W_d Ã_d`` (tilde: piston removed),

    P = (M + α λ_max(M) I)⁻¹ C,

i.e. Tikhonov regularisation relative to the largest eigenvalue of ``M``
(``projection.tikhonov_relative`` in the configuration), solved through Cholesky.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp


@dataclass
class Projection:
    """``P`` (n_dm × n_layer) and the quantities it was built from."""

    p: np.ndarray
    normal: np.ndarray  # M (before regularisation)
    lambda_max: float
    tikhonov: float  # the absolute term α λ_max added to the diagonal


def _dense(a) -> np.ndarray:
    return a.toarray() if sp.issparse(a) else np.asarray(a, dtype=float)


def _remove_weighted_mean(a: np.ndarray, wpix: np.ndarray) -> np.ndarray:
    return a - np.outer(np.ones(a.shape[0]), wpix @ a / wpix.sum())


def accumulate_normal_equations(
    maps: Iterable[tuple[np.ndarray, np.ndarray]],
    weights,
    pixel_weights=None,
    remove_piston: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``M`` and ``C`` from an iterable of ``(A_d, B_d)`` pairs (consumed one at a time).

    ``pixel_weights`` is ``None`` (all ones), one (n_pix,) array for every direction, or a
    sequence with one array per direction.
    """
    w = np.asarray(weights, dtype=float)
    m_acc = c_acc = None
    count = 0
    for d, (a, b) in enumerate(maps):
        a, b = _dense(a), _dense(b)
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"direction {d}: A has {a.shape[0]} pixels, B {b.shape[0]}")
        if pixel_weights is None:
            wp = np.ones(a.shape[0])
        elif isinstance(pixel_weights, np.ndarray) and pixel_weights.ndim == 1:
            wp = pixel_weights
        else:
            wp = np.asarray(pixel_weights[d], dtype=float)
        if remove_piston:
            a, b = _remove_weighted_mean(a, wp), _remove_weighted_mean(b, wp)
        bw = b * (w[d] * wp)[:, None]
        m_acc = bw.T @ b if m_acc is None else m_acc + bw.T @ b
        c_acc = bw.T @ a if c_acc is None else c_acc + bw.T @ a
        count += 1
    if count != w.size:
        raise ValueError(f"{count} directions given, {w.size} weights")
    if m_acc is None or c_acc is None:
        raise ValueError("no directions given: the normal equations are empty")
    return m_acc, c_acc


def projection_matrix(
    maps: Iterable[tuple[np.ndarray, np.ndarray]],
    weights,
    *,
    pixel_weights=None,
    tikhonov_relative: float = 1e-3,
    remove_piston: bool = True,
) -> Projection:
    """The regularised projection ``P`` (module docstring)."""
    m, c = accumulate_normal_equations(maps, weights, pixel_weights, remove_piston)
    lam = float(sla.eigh(m, eigvals_only=True, subset_by_index=[m.shape[0] - 1] * 2)[0])
    reg = tikhonov_relative * lam
    mm = m + reg * np.eye(m.shape[0])
    p = sla.cho_solve(sla.cho_factor(mm, lower=True), c)
    return Projection(p=p, normal=m, lambda_max=lam, tikhonov=reg)


def projection_from_config(
    cfg,
    maps_for_direction: Callable[[float, float], tuple[np.ndarray, np.ndarray]],
    *,
    pixel_weights=None,
    remove_piston: bool = True,
) -> Projection:
    """``P`` over the configured directions (seed Table 4 preset or custom rings).

    ``maps_for_direction(θx, θy)`` [rad] returns ``(A_d, B_d)`` for that direction; the
    weights are those of :func:`~morfeo_calib.config.derived.projection_directions`
    (normalised to 1) and the regularisation is ``cfg.projection.tikhonov_relative``.
    """
    from morfeo_calib.config import derived

    dirs, w = derived.projection_directions(cfg)
    return projection_matrix(
        (maps_for_direction(float(tx), float(ty)) for tx, ty in dirs),
        w,
        pixel_weights=pixel_weights,
        tikhonov_relative=cfg.projection.tikhonov_relative,
        remove_piston=remove_piston,
    )
