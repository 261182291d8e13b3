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

**Zonal factorisation (what the stage uses).** The maps are ``A_d = F_d^L Z_L`` and
``B_d = F_d^D Z_D``: sparse influence samples ``F`` (pixels × zonal elements: each pixel
sees a few actuators of each plane) times the block-diagonal mode-to-command matrices
``Z`` (one dense ``m2c`` per plane). With ``W̄_d = w_d W_d``, ``u_d = (F_d^D)ᵀ W_d 1`` and
``v_d = (F_d^L)ᵀ W_d 1``, piston removal is a rank-one term per direction, so

    M = Z_Dᵀ (Σ_d (F_d^D)ᵀ W̄_d F_d^D) Z_D − Σ_d (w_d / 1ᵀW_d1) (Z_Dᵀu_d)(Z_Dᵀu_d)ᵀ
    C = Z_Dᵀ (Σ_d (F_d^D)ᵀ W̄_d F_d^L) Z_L − Σ_d (w_d / 1ᵀW_d1) (Z_Dᵀu_d)(Z_Lᵀv_d)ᵀ

(:func:`normal_from_overlaps`, the overlaps by pupil tiles in :mod:`.overlaps`): the
same ``M`` and ``C`` to rounding, but the sums
over directions and pixels happen on sparse zonal overlaps, and the modal matrices enter
once. The dense route costs ``2 n_pix n_dm (n_dm + n_layer)`` flops and an
``n_pix × n_layer`` array per direction — 1.2e15 flops and 44 GB per direction for MORFEO
(160 080 pixels, 34 100 layer modes, 17 directions); the factored one is dominated by
``2 n_act,D Σ_ℓ n_act,ℓ n_modes,ℓ + 2 n_layer Σ_k n_act,k n_modes,k`` (about 1e13).
:func:`accumulate_normal_equations` keeps the dense route as the oracle of the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from morfeo_calib.projection.overlaps import Overlaps, ZonalPlane, zonal_overlaps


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
    """The regularised projection ``P`` (module docstring), dense maps."""
    m, c = accumulate_normal_equations(maps, weights, pixel_weights, remove_piston)
    return regularised_projection(m, c, tikhonov_relative)


def regularised_projection(m: np.ndarray, c: np.ndarray, tikhonov_relative: float) -> Projection:
    """``P = (M + α λ_max(M) I)⁻¹ C`` from the normal equations (module docstring)."""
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


def _offsets(blocks: Sequence[np.ndarray], axis: int) -> np.ndarray:
    return np.cumsum([0, *[b.shape[axis] for b in blocks]])


def _sandwich(s: np.ndarray, left: Sequence[np.ndarray], right: Sequence[np.ndarray]):
    """``blkdiag(left)ᵀ · S · blkdiag(right)``, one column block of ``S`` at a time."""
    ra, rm = _offsets(left, 0), _offsets(left, 1)
    ca, cm = _offsets(right, 0), _offsets(right, 1)
    if s.shape != (ra[-1], ca[-1]):
        raise ValueError(f"overlap {s.shape} does not match the bases ({ra[-1]}, {ca[-1]})")
    out = np.empty((int(rm[-1]), int(cm[-1])))
    for j, zr in enumerate(right):
        x = s[:, ca[j] : ca[j + 1]] @ zr  # (n_act,left × n_modes,j)
        for i, zl in enumerate(left):
            out[rm[i] : rm[i + 1], cm[j] : cm[j + 1]] = zl.T @ x[ra[i] : ra[i + 1]]
    return out


def _block_t(blocks: Sequence[np.ndarray], x: np.ndarray) -> np.ndarray:
    """``blkdiag(blocks)ᵀ x``."""
    ra = _offsets(blocks, 0)
    return np.vstack([z.T @ x[ra[i] : ra[i + 1]] for i, z in enumerate(blocks)])


def normal_from_overlaps(
    ov: Overlaps,
    layer_m2c: Sequence[np.ndarray],
    dm_m2c: Sequence[np.ndarray],
    weights,
    remove_piston: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``M`` and ``C`` from the zonal overlaps (module docstring, zonal factorisation):
    equal, to rounding, to :func:`accumulate_normal_equations` of the dense maps
    ``(F_d^L blkdiag(layer_m2c), F_d^D blkdiag(dm_m2c))`` (each ``m2c`` n_act × n_modes,
    in the planes' order of the overlaps)."""
    m = _sandwich(ov.s_dd, dm_m2c, dm_m2c)
    c = _sandwich(ov.s_dl, dm_m2c, layer_m2c)
    if remove_piston:
        k = np.asarray(weights, dtype=float) / ov.pixel_weight_sums
        um = _block_t(dm_m2c, ov.u)  # Z_Dᵀ u_d, one column per direction
        vm = _block_t(layer_m2c, ov.v)
        m -= (um * k) @ um.T
        c -= (um * k) @ vm.T
    return m, c


def factored_projection_from_config(
    cfg,
    points: np.ndarray,
    dms: Sequence[ZonalPlane],
    layers: Sequence[ZonalPlane],
    dm_m2c: Sequence[np.ndarray],
    layer_m2c: Sequence[np.ndarray],
    *,
    pixel_weights=None,
    remove_piston: bool = True,
) -> Projection:
    """:func:`projection_from_config` through the zonal factorisation (module docstring):
    the same ``P`` to rounding, from the planes' zonal models and modal bases, with the
    pupil samples ``points`` (n, 2) [m] seen along each configured direction."""
    from morfeo_calib.config import derived

    dirs, w = derived.projection_directions(cfg)
    ov = zonal_overlaps(points, pixel_weights, dms, layers, dirs, w)
    m, c = normal_from_overlaps(ov, layer_m2c, dm_m2c, w, remove_piston)
    return regularised_projection(m, c, cfg.projection.tikhonov_relative)


def factored_cost(
    n_pix: int,
    layer_sizes: Sequence[tuple[int, int]],
    dm_sizes: Sequence[tuple[int, int]],
    n_directions: int,
    samples_per_pixel: float = 50.0,
) -> tuple[float, float]:
    """``(bytes, flops)`` of :func:`factored_projection_from_config`.

    ``*_sizes`` are ``(n_act, n_modes)`` per plane; ``samples_per_pixel`` the actuators of
    one plane that reach a pupil sample (about 50 at the sampling tolerance). Flops: the
    tile GEMMs of the overlaps (each pixel pairs its DM samples with every plane's, times
    the tile overhead 4), the two sandwiches and the Cholesky and solve of ``P``. Bytes:
    the dense overlaps, ``C``, ``P``, ``M`` and one sandwich column block.
    """
    a_d = sum(a for a, _ in dm_sizes)
    a_l = sum(a for a, _ in layer_sizes)
    n_d = sum(k for _, k in dm_sizes)
    n_l = sum(k for _, k in layer_sizes)
    per_pix = samples_per_pixel * len(dm_sizes)
    planes = len(dm_sizes) + len(layer_sizes)
    flops = 4.0 * 2.0 * n_pix * n_directions * per_pix * samples_per_pixel * planes
    flops += 2.0 * a_d * sum(a * k for a, k in (*layer_sizes, *dm_sizes))
    flops += 2.0 * (n_d + n_l) * sum(a * k for a, k in dm_sizes)
    flops += n_d**3 / 3.0 + 2.0 * n_d * n_d * n_l
    big_k = max(k for _, k in layer_sizes)
    mem = 8.0 * (a_d * (a_d + a_l) + 2 * n_d * n_l + 2 * n_d * n_d + a_d * big_k)
    return mem, flops
