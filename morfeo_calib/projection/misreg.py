"""Virtual-to-physical DM matrix ``Π_misreg`` (seed Eq. comm_mat).

The projection ``P`` and the reconstructor are built for an *ideal* DM: its command
basis (modes or actuators) has sampled shapes ``F_ideal`` (n_pix × n_ideal) on the DM
plane. The physical DM, mis-registered with respect to that ideal grid (shift, rotation,
magnification, anamorphosis — as estimated e.g. by SPRINT), has influence functions
``F_phys`` (n_pix × n_phys) sampled on the same points. ``Π[phys_command, ideal_command]``
is the weighted least-squares fit of every ideal shape by physical commands,

    Π = argmin ‖ W^(1/2) (F_phys Π − F_ideal) ‖²_F
      = (F_physᵀ W F_phys + α λ_max I)⁻¹ F_physᵀ W F_ideal,

with optional Tikhonov regularisation ``α`` relative to the largest eigenvalue (useful
for actuators at the edge of the illuminated area that the fit hardly sees). Commands are
metres of OPD; ``W`` holds per-sample weights (e.g. the illuminated meta-pupil).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp


def virtual_to_physical(
    ideal_shapes,
    physical_shapes,
    *,
    pixel_weights: np.ndarray | None = None,
    tikhonov_relative: float = 0.0,
) -> np.ndarray:
    """``Π`` (n_phys × n_ideal) fitting the ideal shapes with the physical ones."""
    fi = ideal_shapes.toarray() if sp.issparse(ideal_shapes) else np.asarray(ideal_shapes, float)
    fp = (
        physical_shapes.toarray()
        if sp.issparse(physical_shapes)
        else np.asarray(physical_shapes, float)
    )
    if fi.shape[0] != fp.shape[0]:
        raise ValueError(f"ideal shapes have {fi.shape[0]} samples, physical {fp.shape[0]}")
    wp = np.ones(fp.shape[0]) if pixel_weights is None else np.asarray(pixel_weights, float)
    fpw = fp * wp[:, None]
    m = fpw.T @ fp
    lam = float(sla.eigh(m, eigvals_only=True, subset_by_index=[m.shape[0] - 1] * 2)[0])
    m[np.diag_indices_from(m)] += tikhonov_relative * lam
    return sla.cho_solve(sla.cho_factor(m, lower=True), fpw.T @ fi)
