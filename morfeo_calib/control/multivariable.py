"""Multivariable analysis of the loop the products close: the loop matrix, diagonalised.

The HO loop of the runner (:mod:`morfeo_calib.runner.loop`) is, in DM-mode space,

    e = w − M·P(z)·m,     m = C(z)·e,

with ``P(z)`` the delay plant of :func:`~morfeo_calib.control.transfer.delay`, ``C`` the
scalar controller applied to every mode and ``M`` the **loop matrix** of the products:

* ``integrator`` law, ``e = −Mc s``: ``M = Mc D_DM``;
* ``polc`` law, ``e = −Mc s − H m``: ``M = Mc D_DM + H`` (the identity when
  ``H = I − Mc D_DM``, :func:`~morfeo_calib.projection.command.polc_from_command`).

Here ``s = D_DM·(x + m)`` is what the WFS would measure if the telescope were the
products' model (``D_DM``); the analysis certifies the products, not a mis-modelled
telescope. With ``M = V Λ V⁻¹`` the loop decouples into one scalar loop per eigenvalue
λᵢ (the **per-mode loop gain**):

    Sᵢ(z) = 1 / (1 + λᵢ C(z) P(z)) = A / (A + λᵢ B),

``A = den(C)``, ``B = num(C)·num(P)`` (z⁻¹ polynomials, as in
:mod:`~morfeo_calib.control.analysis`). Mode ``i`` is stable when every root of
``A + λᵢ B`` lies strictly inside the unit circle (modulus < 1 − ``STABILITY_TOL``; an
integrator with λ = 0 — a mode the loop does not see — has its pole on the circle and
counts as unstable: its command is a random walk of the noise). ``‖Sᵢ‖∞`` is the peak
of |Sᵢ(e^{jω})| over ω ∈ (−π, π] (λ complex: not symmetric in ω), +∞ when unstable;
the loop's figure is the worst mode. With every λᵢ = 1 it is the scalar analysis of
:func:`~morfeo_calib.control.analysis.analyze` exactly.

Caveat: for a non-normal ``M`` the modal peaks bound the MIMO ‖S‖∞ only up to the
condition number of ``V`` (reported as ``eigenvector_condition``).

Pure functions of arrays and transfer functions: no configuration here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.control.analysis import (
    ESO_SENSITIVITY_LIMIT,
    _omega_grid,
    _polys,
    _zoom_max,
    closed_loop_poles,
)
from morfeo_calib.control.transfer import TransferFunction, polyval_zinv

#: Eigenvalues closer than this (relative to max(1, |λ|)) are analysed once.
EIGENVALUE_MERGE_TOL = 1e-9


def loop_matrix(
    law: str, mc: np.ndarray, d_dm: np.ndarray, h: np.ndarray | None = None
) -> np.ndarray:
    """The loop matrix ``M`` of the module docstring for ``law`` (``integrator``/``polc``)."""
    if law not in ("integrator", "polc"):
        raise ValueError(f"unknown control law {law!r}")
    md = np.asarray(mc, dtype=np.float64) @ np.asarray(d_dm, dtype=np.float64)
    return loop_matrix_from(law, md, h)


def loop_matrix_from(law: str, md: np.ndarray, h: np.ndarray | None = None) -> np.ndarray:
    """:func:`loop_matrix` from ``Mc D_DM`` already formed (float64; not copied for the
    integrator law)."""
    if law == "integrator":
        return md
    if law == "polc":
        if h is None or np.shape(h) != md.shape:
            raise ValueError(f"the POLC law needs H of shape {md.shape}")
        return md + np.asarray(h, dtype=np.float64)
    raise ValueError(f"unknown control law {law!r}")


def scalar_identity(m: np.ndarray) -> complex | None:
    """``c`` when ``m`` is ``c I`` to within the eigenvalue merge tolerance, else ``None``.

    With ``c = tr(m)/n`` and ``E = m − c I``, every eigenvalue of ``m`` lies within
    ``‖E‖₂ ≤ ‖E‖_F`` of ``c`` (Bauer–Fike: ``c I`` is normal); when ``‖E‖_F ≤``
    :data:`EIGENVALUE_MERGE_TOL` ``· max(1, |c|)`` every mode would be analysed as one
    loop gain anyway, so the ``O(n³)`` eigendecomposition is not needed. The POLC loop
    matrix with ``H = I − Mc D_DM`` is such a matrix (``c = 1``, ``‖E‖`` at rounding).
    """
    n = m.shape[0]
    if n == 0:
        return None
    c = complex(np.trace(m)) / n
    e = np.array(m, dtype=complex if np.iscomplexobj(m) else np.float64, copy=True)
    e[np.diag_indices(n)] -= c if np.iscomplexobj(m) else c.real
    if float(np.linalg.norm(e)) <= EIGENVALUE_MERGE_TOL * max(1.0, abs(c)):
        return c
    return None


def mode_poles(controller: TransferFunction, delay_frames: float, lam: complex) -> np.ndarray:
    """Closed-loop poles (z-plane) of the mode of loop gain ``lam``: those of the scalar
    analysis at the complex gain scale ``lam``
    (:func:`~morfeo_calib.control.analysis.closed_loop_poles`, the one delay rule);
    ``[∞]`` for an ill-posed (algebraic) loop."""
    try:
        return closed_loop_poles(controller, delay_frames, complex(lam))
    except ValueError:
        return np.array([np.inf + 0j])


def mode_sensitivity_peak(
    controller: TransferFunction, delay_frames: float, lam: complex
) -> tuple[float, bool]:
    """(‖S‖∞, stable) of the mode of loop gain ``lam`` (module docstring)."""
    lp = _polys(controller, delay_frames)
    a, b = lp.A, lp.B
    if not lp.stable(complex(lam)):  # the scalar analysis' rule at a complex gain
        return math.inf, False
    poles = lp.poles(complex(lam))

    def mag(w: np.ndarray) -> np.ndarray:
        z = np.exp(1j * w)
        pa = polyval_zinv(a, z)
        return np.abs(pa / (pa + lam * polyval_zinv(b, z)))

    ang = np.angle(poles)
    half = _omega_grid(np.abs(ang))
    w = np.unique(np.concatenate([-half[::-1], half]))
    peak, _ = _zoom_max(mag, w, mag(w))
    return float(peak), True


@dataclass(frozen=True)
class ModalLoopAnalysis:
    """Per-mode figures of one loop matrix (module docstring); modes sorted by loop gain
    (real part, then imaginary part), so the order never depends on ``eig``'s."""

    loop_gains: np.ndarray  # (n,) complex eigenvalues λᵢ of M
    sensitivity_peaks: np.ndarray  # (n,) ‖Sᵢ‖∞, inf where unstable
    stable: np.ndarray  # (n,) bool
    scalar_sensitivity_peak: float  # the λ = 1 loop (the scalar analysis)
    eigenvector_condition: float
    sensitivity_limit: float = ESO_SENSITIVITY_LIMIT

    @property
    def worst_sensitivity_peak(self) -> float:
        return float(np.max(self.sensitivity_peaks)) if self.sensitivity_peaks.size else 0.0

    @property
    def n_unstable(self) -> int:
        return int(np.count_nonzero(~self.stable))

    @property
    def n_above_limit(self) -> int:
        return int(np.count_nonzero(self.sensitivity_peaks > self.sensitivity_limit))

    def to_dict(self, max_listed: int = 10) -> dict:
        """JSON-ready summary: extremes of the loop gains, worst modes, unstable ones."""
        lam = self.loop_gains
        order = np.argsort(-np.where(np.isfinite(self.sensitivity_peaks),
                                     self.sensitivity_peaks, np.inf))  # fmt: skip
        worst = [
            {"loop_gain": [float(lam[i].real), float(lam[i].imag)],
             "sensitivity_peak": _finite(self.sensitivity_peaks[i])}
            for i in order[:max_listed]
        ]  # fmt: skip
        unstable = [[float(x.real), float(x.imag)] for x in lam[~self.stable][:max_listed]]
        return {
            "n_modes": int(lam.size),
            "loop_gain_real_min": float(lam.real.min()) if lam.size else None,
            "loop_gain_real_max": float(lam.real.max()) if lam.size else None,
            "loop_gain_abs_imag_max": float(np.abs(lam.imag).max()) if lam.size else None,
            "worst_sensitivity_peak": _finite(self.worst_sensitivity_peak),
            "scalar_sensitivity_peak": _finite(self.scalar_sensitivity_peak),
            "sensitivity_limit": float(self.sensitivity_limit),
            "n_above_limit": self.n_above_limit,
            "n_unstable": self.n_unstable,
            "unstable_loop_gains": unstable,
            "worst_modes": worst,
            "eigenvector_condition": _finite(self.eigenvector_condition),
        }


def _finite(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def _merge_keys(lam: np.ndarray) -> np.ndarray:
    """For sorted ``lam``: index of the eigenvalue each one is analysed as (itself, or
    the previous representative when within the merge tolerance)."""
    rep = np.arange(lam.size)
    for i in range(1, lam.size):
        j = rep[i - 1]
        if abs(lam[i] - lam[j]) <= EIGENVALUE_MERGE_TOL * max(1.0, abs(lam[j])):
            rep[i] = j
    return rep


def analyze_modes(
    controller: TransferFunction,
    delay_frames: float,
    loop_gains: np.ndarray,
    *,
    s_max: float = ESO_SENSITIVITY_LIMIT,
    eigenvector_condition: float = 1.0,
) -> ModalLoopAnalysis:
    """Per-mode analysis of the scalar ``controller`` closing modes of these loop gains."""
    lam = np.asarray(loop_gains, dtype=complex).ravel()
    lam = lam[np.lexsort((lam.imag, lam.real))]
    rep = _merge_keys(lam)
    peaks = np.empty(lam.size)
    stable = np.empty(lam.size, dtype=bool)
    for i in range(lam.size):
        if rep[i] == i:
            peaks[i], stable[i] = mode_sensitivity_peak(controller, delay_frames, lam[i])
        else:
            peaks[i], stable[i] = peaks[rep[i]], stable[rep[i]]
    scalar, _ = mode_sensitivity_peak(controller, delay_frames, 1.0)
    return ModalLoopAnalysis(lam, peaks, stable, scalar, float(eigenvector_condition), s_max)


def analyze_loop_matrix(
    controller: TransferFunction,
    delay_frames: float,
    m: np.ndarray,
    *,
    s_max: float = ESO_SENSITIVITY_LIMIT,
) -> ModalLoopAnalysis:
    """Diagonalise the loop matrix ``m`` and analyse every mode (module docstring); a
    scalar multiple of the identity to the merge tolerance (:func:`scalar_identity`) is
    analysed as that one loop gain without an eigendecomposition."""
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"the loop matrix must be square, got {m.shape}")
    c = scalar_identity(m)
    if c is not None:  # m = c I to the merge tolerance: one loop gain, normal (cond 1)
        return analyze_modes(
            controller, delay_frames, np.full(m.shape[0], c), s_max=s_max, eigenvector_condition=1.0
        )
    lam, v = np.linalg.eig(m)
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(v)) if m.size else 1.0
    return analyze_modes(controller, delay_frames, lam, s_max=s_max, eigenvector_condition=cond)
