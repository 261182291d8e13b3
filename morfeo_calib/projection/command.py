"""Command matrix ``Mc = Π_misreg · P · R · F_TTF`` and the POLC matrices (seed App. C).

Shapes (DESIGN.md): ``R[layer_mode, slope]``, ``P[dm_command, layer_mode]``,
``Π[phys_command, dm_command]``, ``D_DM[slope, dm_command]``, ``Mc[phys_command, slope]``.
``F_TTF`` is a :class:`~morfeo_calib.tomography.ttf.TTFFilter` applied from the right
(identity minus a low-rank projector; never formed).

POLC (pseudo-open-loop control): ``H = I − P R D_DM`` propagates the DM commands into
the pseudo-open-loop slopes; with an integrator the closed loop's static gain is
``T_ss = H⁻¹ P R = (I − P R D_DM)⁻¹ P R``. With ``P = I`` and ``D_DM = D`` it reduces to
``Cφ Dᵀ Cn⁻¹`` (seed Eq. final_result).

The seed writes ``H = I − P R D_DM`` for a reconstructor ``R`` applied to raw slopes. The
runner applies the POLC law as ``e = −Mc s − H m``, which is the pseudo-open-loop
estimate minus the applied command, ``−Mc (s − D_DM m) − m``, only when

    H = I − Mc D_DM,      Mc = Π P R F_TTF,

i.e. with the same factors (``Π`` and ``F_TTF`` included) in ``H`` as in ``Mc``. Since
``R`` is computed for TTF-filtered slopes and ``Cn`` is not white, ``R (I − F_TTF) D_DM``
does not vanish and ``I − Π P R D_DM`` differs from it (12 % on mini): the loop matrix
``H + Mc D_DM`` would then not be the identity. :func:`polc_from_command` and
:func:`command_and_polc` build ``H`` from ``Mc`` itself, so the two are consistent by
construction; :func:`polc_matrix` is the seed's form (equal to them without ``F_TTF``).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla

from morfeo_calib.tomography.mmse import MMSEDiagnostics, projected_reconstructor
from morfeo_calib.tomography.ttf import TTFFilter


def command_matrix(
    r: np.ndarray,
    *,
    p: np.ndarray | None = None,
    pi: np.ndarray | None = None,
    ttf: TTFFilter | None = None,
) -> np.ndarray:
    """``Π · P · R · F_TTF`` (any factor may be omitted: identity), products left to right
    from the smallest dimension: ``P R`` first, then ``Π``, then ``F_TTF`` from the right.

    Computed in the dtype of ``R`` (the configuration's ``compute.dtype``): ``P`` and ``Π``
    (float64 products) are rounded to it first, so that a float32 configuration does not
    promote the ``n_dm × n_layer × n_slopes`` product (and ``R``) to float64.
    """
    mc = r if p is None else np.asarray(p, dtype=r.dtype) @ r
    if pi is not None:
        mc = np.asarray(pi, dtype=mc.dtype) @ mc
    if ttf is not None:
        mc = ttf.apply_right(mc, overwrite=mc is not r)
    return mc


def polc_from_command(
    mc: np.ndarray, d_dm: np.ndarray, *, md: np.ndarray | None = None
) -> np.ndarray:
    """``H = I − Mc D_DM`` (n_dm × n_dm), float64: the POLC matrix consistent with ``Mc``
    (module docstring), so that ``−Mc s − H m = −Mc (s − D_DM m) − m`` exactly.
    ``md``: the float64 product ``Mc D_DM`` when the caller has already formed it."""
    if mc.shape[1] != d_dm.shape[0] or mc.shape[0] != d_dm.shape[1]:
        raise ValueError(f"Mc {mc.shape} and D_DM {d_dm.shape} do not close a loop")
    if md is None:
        md = np.asarray(mc, dtype=np.float64) @ np.asarray(d_dm, dtype=np.float64)
    elif md.shape != (mc.shape[0], mc.shape[0]):
        raise ValueError(f"Mc D_DM has shape {md.shape}, expected {(mc.shape[0],) * 2}")
    return np.eye(mc.shape[0]) - md


def command_and_polc(
    r: np.ndarray,
    d_dm: np.ndarray,
    *,
    p: np.ndarray | None = None,
    pi: np.ndarray | None = None,
    ttf: TTFFilter | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(Mc, H)`` from the same factors: ``Mc = Π P R F_TTF`` (:func:`command_matrix`)
    and ``H = I − Mc D_DM`` (:func:`polc_from_command`)."""
    mc = command_matrix(r, p=p, pi=pi, ttf=ttf)
    return mc, polc_from_command(mc, d_dm)


def polc_matrix(p: np.ndarray | None, r: np.ndarray, d_dm: np.ndarray) -> np.ndarray:
    """The seed's ``H = I − P R D_DM`` (n_dm × n_dm); ``p=None`` means ``P = I``.

    Consistent with the command matrix ``P R`` only when that has no ``F_TTF`` (and no
    ``Π`` beyond what ``p`` holds): the stages use :func:`polc_from_command`.
    """
    rd = r @ d_dm
    prd = rd if p is None else p @ rd
    return np.eye(prd.shape[0]) - prd


def polc_steady_state(p: np.ndarray | None, r: np.ndarray, d_dm: np.ndarray) -> np.ndarray:
    """``T_ss = (I − P R D_DM)⁻¹ P R`` through an LU factorization of ``H``."""
    h = polc_matrix(p, r, d_dm)
    pr = r if p is None else p @ r
    return sla.lu_solve(sla.lu_factor(h), pr)


def command_matrix_projected(
    d: np.ndarray,
    cn_inv,
    cphi_inv,
    p: np.ndarray,
    *,
    pi: np.ndarray | None = None,
    ttf: TTFFilter | None = None,
    **options,
) -> tuple[np.ndarray, MMSEDiagnostics]:
    """``Π · P · N⁻¹ Dᵀ Cn⁻¹ · F_TTF`` without storing ``R`` (the full-scale route).

    ``options`` go to :func:`~morfeo_calib.tomography.mmse.projected_reconstructor`
    (``dtype``, ``method``, ``block``, ``overwrite_d``, ``overwrite_p``).
    """
    pr, diag = projected_reconstructor(d, cn_inv, cphi_inv, p, **options)
    t0 = time.perf_counter()
    if pi is not None:
        pr = np.matmul(pi.astype(pr.dtype, copy=False), pr)
    diag.timings_s["pi"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if ttf is not None:
        ttf.apply_right(pr, overwrite=True)
    diag.timings_s["ttf"] = time.perf_counter() - t0
    return pr, diag
