"""The runner's own MMSE HO reconstructor: optimal for the runner's truth, no pipeline code.

The gate's paired reference (:mod:`~morfeo_calib.runner.reference`) must be as good as
correct products can be, so that a product 10 % worse stands out. This module builds the
minimum-mean-square-error estimate of the DM commands from the LGS slopes *for the
runner's own statistics*: its layers (true heights along the line of sight, true Cn²
fractions, r0, L0 — :func:`~morfeo_calib.runner.phase_screens.atmosphere_layers`), its
von Kármán covariance (the closed form of
:func:`~morfeo_calib.runner.phase_screens.von_karman_structure_function`, the statistics
its screens are drawn from), its SH operators (the model's own layer → slope matrices,
cone effect included), its noise (:class:`~morfeo_calib.runner.sh_noise.NoiseModel`
covariances) and its DMs at their true placement. Nothing of ``atmosphere/``,
``tomography/`` or ``projection/`` is used.

Model (SI: OPD in m, slopes in rad):

* each runner layer ``l`` is represented by bilinear interpolation from a node grid of
  pitch ``h`` (:data:`NODE_PITCH_FRACTION` of the LGS subaperture: 0.4 m on mini) that
  covers the layer's window; the node OPD ``w_l`` has the covariance
  ``Σ_l(r) = (λ/2π)² (σ² − D(r)/2)`` of the layer's r0 and L0; layers independent;
* LGS slopes ``s = Σ_l G_l w_l + n``, ``G_l`` the model's layer → slope operator composed
  with the node interpolation, ``n`` the sensors' noise (2 × 2 per subaperture);
* science residual over the in-field directions ``r = Q (Σ_l S_l w_l − A c)``: ``S_l``
  the model's layer → science operator, ``A`` the DMs' OPD at the science points (the
  model's own DM samplers), ``Q`` removing piston and tip-tilt per direction (the gate's
  metric is the tip-tilt-removed field residual; tip-tilt is the NGS loops').

The reconstructor ``c = R s`` minimising ``E‖r‖²`` among those blind to each LGS's own
tip, tilt and focus (``R = R F``, ``F`` the projector off the runner's TT/focus slope
signatures, as the products' F_TTF) is

    R* = (AᵀQA + εI)⁻¹ · AᵀQ S Σ Gᵀ F · (F C_ss F + (I − F))⁻¹,   C_ss = G Σ Gᵀ + C_n,

``ε`` = :data:`FIT_REGULARISATION` × the largest eigenvalue of ``AᵀQA`` (the DMs' piston
and tip-tilt, and actuators the science field does not see, stay at zero).

:func:`expected_residual` gives, for *any* actuator-space reconstructor ``R``, the
expected field residual ``√(E‖r‖²/N)`` [m RMS, TT removed] of the static estimate under
this model — a deterministic figure (no realisation spread) that the gate compares with
the optimum's (check ``reference_model_residual_ratio``). It omits what the node model
omits (phase below the node pitch) and the temporal error, both common to every
reconstructor; the closed-loop paired ratio (``reference_residual_ratio``) includes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
import scipy.sparse as sp

from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures
from morfeo_calib.runner.grid import Grid2D
from morfeo_calib.runner.phase_screens import (
    reference_wavelength_m,
    von_karman_structure_function,
    von_karman_variance,
)
from morfeo_calib.runner.physical_model import PhysicalModel

#: Node pitch of the layer model, as a fraction of the smallest LGS subaperture pitch.
NODE_PITCH_FRACTION = 0.5
#: Regularisation of the DM fit ``AᵀQA``, relative to its largest eigenvalue.
FIT_REGULARISATION = 1e-4


@dataclass(frozen=True, eq=False)
class RunnerStatistics:
    """Second-order statistics of the runner's LGS slopes and science residual (module
    docstring), reduced to what the estimator and :func:`expected_residual` need.

    ``css`` (n_lgs_slopes²) [rad²]; ``k = AᵀQ S Σ Gᵀ`` (n_actuators, n_lgs_slopes) [m² /
    rad]; ``b = AᵀQA`` (n_actuators²); ``open_loop`` = ``tr(Q S Σ Sᵀ Q)`` [m²]; ``n_points``
    the number of science samples (in-field directions × pupil points); ``ttf`` the
    orthonormal TT/focus slope signatures (n_lgs_slopes, 3 per LGS).
    """

    css: np.ndarray
    k: np.ndarray
    b: np.ndarray
    open_loop: float
    n_points: int
    ttf: np.ndarray
    node_pitch_m: float


def lgs_rows(pm: PhysicalModel) -> np.ndarray:
    """Indices of the LGS slopes in the model's slope vector (config order)."""
    names = [s.name for s in pm.wfs if s.kind == "lgs"]
    return np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in names]
    )


def node_grid(window: Grid2D, pitch_m: float) -> Grid2D:
    """A node grid of ``pitch_m`` whose corner is the window's and which covers it."""
    ny, nx = window.shape
    mx = math.ceil((nx - 1) * window.pixel / pitch_m - 1e-9) + 1
    my = math.ceil((ny - 1) * window.pixel / pitch_m - 1e-9) + 1
    return Grid2D(window.x0, window.y0, pitch_m, (max(my, 2), max(mx, 2)))


class StationaryCovariance:
    """The von Kármán OPD covariance [m²] between the nodes of ``grid``, applied without
    forming it: a function of the node lag alone (a Toeplitz-block-Toeplitz matrix), so
    ``Σ X`` is a circulant convolution by FFT of the lag kernel ``Σ(r) = (λ/2π)² (σ² −
    D(r)/2)``."""

    def __init__(self, grid: Grid2D, r0_m: float, outer_scale_m: float, wavelength_m: float):
        self.grid = grid
        my, mx = grid.shape
        self.fft_shape = (sfft.next_fast_len(2 * my - 1), sfft.next_fast_len(2 * mx - 1))
        py, px = self.fft_shape
        di = np.arange(py)
        dj = np.arange(px)
        di = np.where(di < my, di, di - py)  # lags −(my−1) … my−1 (the rest unused)
        dj = np.where(dj < mx, dj, dj - px)
        r = grid.pixel * np.hypot(di[:, None], dj[None, :])
        var = von_karman_variance(r0_m, outer_scale_m)
        c = var - 0.5 * von_karman_structure_function(r, r0_m, outer_scale_m)
        c[0, 0] = var
        self.kernel = c * (wavelength_m / (2.0 * math.pi)) ** 2
        self._kernel_ft = sfft.rfft2(self.kernel)

    def lag_value(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``Σ[a, b]`` for flat node indices ``a``, ``b``."""
        mx = self.grid.shape[1]
        py, px = self.fft_shape
        return self.kernel[(a // mx - b // mx) % py, (a % mx - b % mx) % px]

    def apply(self, x: np.ndarray, chunk: int = 64) -> np.ndarray:
        """``Σ X`` for ``X`` (n_nodes, m)."""
        x = np.asarray(x, dtype=float)
        my, mx = self.grid.shape
        out = np.empty_like(x)
        for a in range(0, x.shape[1], chunk):
            blk = x[:, a : a + chunk].T.reshape(-1, my, mx)
            y = sfft.irfft2(sfft.rfft2(blk, s=self.fft_shape) * self._kernel_ft, s=self.fft_shape)
            out[:, a : a + chunk] = y[:, :my, :mx].reshape(blk.shape[0], -1).T
        return out

    def dense(self) -> np.ndarray:
        """The full matrix (tests; size² entries)."""
        n = self.grid.size
        idx = np.arange(n)
        return self.lag_value(idx[:, None], idx[None, :])


def noise_covariance(pm: PhysicalModel) -> sp.csr_matrix:
    """LGS slope-noise covariance [rad²] (sparse: the x/y pair of each subaperture)."""
    blocks = []
    for s in pm.wfs:
        if s.kind != "lgs":
            continue
        c = s.noise.covariance
        n = len(c)
        i = np.arange(n)
        rows = np.concatenate([i, i + n, i, i + n])
        cols = np.concatenate([i, i + n, i + n, i])
        vals = np.concatenate([c[:, 0, 0], c[:, 1, 1], c[:, 0, 1], c[:, 1, 0]])
        if not pm.options.noise:
            vals = 0.0 * vals
        blocks.append(sp.csr_matrix((vals, (rows, cols)), shape=(2 * n, 2 * n)))
    return sp.block_diag(blocks, format="csr")


def science_dm_response(pm: PhysicalModel, field: np.ndarray) -> np.ndarray:
    """``A`` (n_field_points, n_actuators) [m/m]: each actuator's OPD at the science
    samples of the in-field directions ``field`` (the model's own DM samplers)."""
    n_pts = pm.science_pupil.n_points
    rows = (field[:, None] * n_pts + np.arange(n_pts)[None, :]).ravel()
    a = np.zeros((rows.size, pm.n_commands))
    for d, smp in zip(pm.dms, pm._dm_samplers, strict=True):
        cols = pm.command_slices[d.name]
        for j in range(cols.start, cols.stop):
            e = np.zeros(d.n_actuators)
            e[j - cols.start] = 1.0
            a[:, j] = smp.sample(e)[rows]
    return a


def tip_tilt_basis(pm: PhysicalModel, n_dir: int) -> sp.csr_matrix:
    """``U`` (n_dir · n_points, 3 n_dir): orthonormal piston, x, y per direction (``Q = I −
    U Uᵀ``)."""
    p = pm.science_pupil
    u1 = np.linalg.qr(np.column_stack([np.ones(p.n_points), p.x, p.y]))[0]
    return sp.kron(sp.eye(n_dir), sp.csr_matrix(u1), format="csr")


def low_order_shapes(pm: PhysicalModel) -> np.ndarray:
    """(n_actuators, 5 per DM): each DM's tip, tilt and quadratic shapes (x, y, x², xy, y²
    at its actuator positions, zero on the other DMs) — the span the NGS loops correct
    (tip-tilt, focus, plate scale), left out of the HO metric by ``low_order=False``."""
    out = []
    for d in pm.dms:
        x, y = d.positions[:, 0], d.positions[:, 1]
        r = max(float(np.max(np.hypot(x, y))), 1e-12)
        x, y = x / r, y / r
        cols = pm.command_slices[d.name]
        for v in (x, y, x * x, x * y, y * y):
            c = np.zeros(pm.n_commands)
            c[cols] = v
            out.append(c)
    return np.column_stack(out)


def runner_statistics(
    pm: PhysicalModel,
    node_pitch_m: float | None = None,
    noise_gain: float = 1.0,
    low_order: bool = True,
) -> RunnerStatistics:
    """The statistics of the module docstring for the model ``pm`` (its elevation, its
    true DM placement, its noise); ``noise_gain`` scales the noise covariance (e.g. a
    closed loop's noise-variance gain; the gate uses 1, the static estimate)."""
    cfg = pm.cfg
    lgs = [s for s in pm.wfs if s.kind == "lgs"]
    if node_pitch_m is None:
        node_pitch_m = NODE_PITCH_FRACTION * min(s.sampling.pitch_m for s in lgs)
    rows = lgs_rows(pm)
    field = np.flatnonzero(pm.directions.in_field)
    n_pts = pm.science_pupil.n_points
    sci_rows = (field[:, None] * n_pts + np.arange(n_pts)[None, :]).ravel()
    u = tip_tilt_basis(pm, field.size)
    a = science_dm_response(pm, field)
    qa = a - u @ (u.T @ a)
    ue = None
    if not low_order:  # the NGS loops' span out of the metric as well (Q' = Q − Uₑ Uₑᵀ)
        ue = np.linalg.qr(qa @ low_order_shapes(pm))[0]
        qa -= ue @ (ue.T @ qa)
    b = qa.T @ qa
    lam = reference_wavelength_m(cfg)
    css = np.zeros((rows.size, rows.size))
    k = np.zeros((pm.n_commands, rows.size))
    open_loop = 0.0
    for screen, to_s, to_sci in zip(
        pm.screens, pm._layer_to_slopes, pm._layer_to_science, strict=True
    ):
        window = screen.grid
        nodes = node_grid(window, node_pitch_m)
        wx, wy = window.coordinates()
        interp = nodes.bilinear(wx.ravel(), wy.ravel())
        g = (to_s[rows] @ interp).tocsr()  # (n_lgs_slopes, n_nodes)
        s = (to_sci[sci_rows] @ interp).tocsr()  # (n_field_points, n_nodes)
        sigma = StationaryCovariance(nodes, screen.layer.r0_m, cfg.atmosphere.outer_scale_m, lam)
        gs = sigma.apply(g.T.toarray())  # Σ Gᵀ (n_nodes, n_lgs_slopes)
        css += np.asarray(g @ gs)
        k += np.asarray((s.T @ qa).T @ gs)
        sts = (s.T @ s).tocoo()
        stu = np.asarray((s.T @ u).todense())
        open_loop += float(np.sum(sts.data * sigma.lag_value(sts.row, sts.col)))
        open_loop -= float(np.sum(stu * sigma.apply(stu)))
        if ue is not None:
            ste = np.asarray(s.T @ ue)
            open_loop -= float(np.sum(ste * sigma.apply(ste)))
    css += noise_gain * noise_covariance(pm).toarray()
    ttf = np.hstack([np.linalg.qr(runner_ttf_signatures(pm, s.name)[rows])[0] for s in lgs])
    return RunnerStatistics(
        css=css,
        k=k,
        b=b,
        open_loop=open_loop,
        n_points=int(sci_rows.size),
        ttf=ttf,
        node_pitch_m=float(node_pitch_m),
    )


def mmse_reconstructor(
    st: RunnerStatistics,
    basis: np.ndarray | None = None,
    fit_regularisation: float = FIT_REGULARISATION,
) -> np.ndarray:
    """``R*`` of the module docstring, (n_actuators, n_lgs_slopes) [m/rad]; with ``basis``
    ``M`` (n_actuators, n_modes) the optimum among reconstructors whose commands lie in
    its span, in those modes (n_modes, n_lgs_slopes) [mode units/rad]:
    ``(MᵀAᵀQAM + εI)⁻¹ Mᵀ K F (F C_ss F + (I − F))⁻¹`` (the best the DMs can do driven
    through those modes; the actuator-space reconstructor is ``M R*``)."""
    u = st.ttf
    m = np.eye(st.b.shape[0]) if basis is None else np.asarray(basis, dtype=float)
    if m.shape[0] != st.b.shape[0]:
        raise ValueError(f"basis has {m.shape[0]} actuators, the DMs {st.b.shape[0]}")
    # F C F + U Uᵀ with F = I − U Uᵀ, from the rank-3-per-LGS U (no dense F products)
    cu = st.css @ u
    cf = st.css - u @ cu.T - cu @ u.T + u @ ((u.T @ cu) @ u.T) + u @ u.T
    km = m.T @ st.k  # the modes' K first: Mᵀ K F (F C F + (I − F))⁻¹
    km -= (km @ u) @ u.T
    w = np.linalg.solve(cf, km.T).T  # (cf symmetric)
    b = m.T @ st.b @ m
    eps = fit_regularisation * float(np.linalg.eigvalsh(b)[-1])
    r = np.linalg.solve(b + eps * np.eye(b.shape[0]), w)
    return r - (r @ u) @ u.T  # exactly blind to the TT/focus signatures


def modal_statistics(st: RunnerStatistics, basis: np.ndarray) -> RunnerStatistics:
    """``st`` in the modes of ``basis`` ``M`` (n_actuators, n_modes): ``k → Mᵀ k``,
    ``b → Mᵀ b M``. :func:`mmse_reconstructor` of it (no basis) is the modal optimum of
    ``st`` with ``basis``, and :func:`expected_residual` of it takes modal
    reconstructors (n_modes, n_lgs_slopes) — the same figures, at the modes' size."""
    from dataclasses import replace

    m = np.asarray(basis, dtype=float)
    return replace(st, k=m.T @ st.k, b=m.T @ st.b @ m)


def expected_residual(st: RunnerStatistics, r: np.ndarray) -> float:
    """``√(E‖Q(φ − A R s)‖² / N)`` [m RMS] of the static estimate ``c = R s`` (any
    actuator-space reconstructor ``R``, (n_actuators, n_lgs_slopes)) under the model."""
    r = np.asarray(r, dtype=float)
    if r.shape != st.k.shape:
        raise ValueError(f"reconstructor of shape {r.shape}, expected {st.k.shape}")
    v = st.open_loop - 2.0 * float(np.sum(r * st.k)) + float(np.sum((st.b @ r) * (r @ st.css)))
    return math.sqrt(max(v, 0.0) / st.n_points)
