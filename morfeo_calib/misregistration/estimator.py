"""SPRINT estimate of one (WFS, DM) mis-registration from a measured probe interaction.

After Heritier-Salama et al. 2021 (MNRAS 504, 4274). Notation (SI throughout: shifts
[m], rotation [rad], magnification and anamorphoses [1]; matrices [rad of slope per m RMS
of mode]):

* ``m``: the measured matrix (n_slopes, n_probes) of
  :class:`~morfeo_calib.misregistration.measurement.MeasuredInteraction`;
* ``d(p)``: the closed-form model of the probes at the mis-registration ``p``
  (:func:`~morfeo_calib.misregistration.sensitivity.model_matrix`);
* ``g_j(p) = ⟨m_j, d_j(p)⟩ / ⟨d_j(p), d_j(p)⟩``: the optical gain of probe ``j``
  (per-probe normalisation: the loop's optical gains, the probe amplitudes' calibration
  and the WFS gain scale columns and carry no geometry); ``m_j / g_j`` is the
  gain-normalised measurement;
* ``Σ``: the gain-free meta-sensitivity at the working point ``p0``
  (:meth:`~morfeo_calib.misregistration.sensitivity.MetaSensitivity.gain_free`).

Procedure (:func:`estimate_pair`):

1. :func:`~morfeo_calib.misregistration.measurement.check_measurement` (shape, finite,
   non-zero); the probes must be controlled modes of the DM's basis;
2. signal test at ``p0 = initial``: the mean over probes of the column correlation
   ``⟨m_j, d_j⟩ / (|m_j| |d_j|)`` must reach ``settings.min_signal_correlation`` and
   every gain must be positive, else :class:`BadMeasurement` (pure noise, the wrong DM or
   WFS, a sign error) — never an estimate;
3. chord (fixed-sensitivity Gauss-Newton) iterations ``Δp = Σ⁺ vec(m/g(p) − d(p))``, the
   model and the gains re-evaluated at every estimate, ``Σ`` kept; a step that would
   displace the DM by more than :data:`MAX_STEP_PITCH` is shortened to about that (a
   trust region: far from the working point the linear step is a direction, not a
   distance — a 1.16-pitch truth whose first full step overshoots to 1.55 pitch is
   walked to in 8 iterations; practical capture range ~1.25 pitch on mini's M4);
4. re-centring: ``Σ`` is recomputed at the current estimate (at most
   ``settings.max_recentrings`` times) when the estimate lies more than
   ``settings.recentre_beyond_pitch`` from the working point
   (:func:`~morfeo_calib.misregistration.metric.displacement_pitch`);
5. convergence when a step displaces the DM by less than ``settings.convergence_pitch``.

An estimate is returned invalid (``valid=False`` with the reason; nothing raised) for a
step, or a total displacement from ``initial``, beyond ``settings.capture_range_pitch``;
non-finite values; a divergence (the relative residual grows by more than
:data:`DIVERGENCE_GROWTH` from one iteration to the next); parameters the probes cannot
separate (singular ``ΣᵀΣ``); or no convergence within ``settings.max_iterations``.

Uncertainty: to first order the gain normalisation leaves the noise of each column
orthogonal to its model (``r_j ≈ (I − P_{d_j}) n_j / g_j``), so
``cov = (ΣᵀΣ)⁻¹ Σᵀ W Σ (ΣᵀΣ)⁻¹`` with ``W = σ² / g_j²`` on probe ``j``'s rows and
``σ = measured.noise_rms``; without it, ``σ`` is the RMS of the gain-normalised fit
residual with ``n_slopes·n_probes − n_params − n_probes`` degrees of freedom and
``cov = σ² (ΣᵀΣ)⁻¹``.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.config.models import MisregistrationEstimation, SystemConfig
from morfeo_calib.interaction.blocks import wfs_geometry
from morfeo_calib.misregistration.measurement import (
    BadMeasurement,
    MeasuredInteraction,
    check_measurement,
)
from morfeo_calib.misregistration.metric import dm_frame
from morfeo_calib.misregistration.parameters import PairEstimate, check_names, vector, with_vector
from morfeo_calib.misregistration.probes import probe_m2c
from morfeo_calib.misregistration.sensitivity import meta_sensitivity, model_matrix, vec
from morfeo_calib.modes.planes import ModalBasis, modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

#: Relative growth of the fit residual between two iterations that counts as divergence.
DIVERGENCE_GROWTH = 0.2
#: Largest DM displacement [pitch] of one iteration's step (trust region, step 3).
MAX_STEP_PITCH = 0.5


def optical_gains(measured: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Per-probe gains ``g_j = ⟨m_j, d_j⟩ / ⟨d_j, d_j⟩`` (dimensionless), columns of the
    (n_slopes, n_probes) ``measured`` and ``model``."""
    num = np.einsum("ij,ij->j", measured, model)
    den = np.einsum("ij,ij->j", model, model)
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / den


def column_correlations(measured: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Normalised correlation ``⟨m_j, d_j⟩ / (|m_j| |d_j|)`` of each probe column."""
    num = np.einsum("ij,ij->j", measured, model)
    den = np.linalg.norm(measured, axis=0) * np.linalg.norm(model, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / den


def _fit(m: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Gains, gain-normalised residual vec(m/g − d) and its norm relative to |d|."""
    g = optical_gains(m, d)
    r = vec(m / g - d)
    return g, r, float(np.linalg.norm(r) / np.linalg.norm(d))


def estimate_pair(
    cfg: SystemConfig,
    measured: MeasuredInteraction,
    *,
    basis: ModalBasis | None = None,
    initial: Misregistration | None = None,
    settings: MisregistrationEstimation | None = None,
) -> PairEstimate:
    """SPRINT estimate of the mis-registration of ``measured.dm`` seen by ``measured.wfs``
    (module docstring). ``basis``: the DM's modal basis (default computed); ``initial``:
    the working point and first guess (default none); ``settings``: default
    ``cfg.misregistration``. Raises :class:`BadMeasurement` for an unusable measurement;
    returns an invalid :class:`PairEstimate` when the iterations fail."""
    s = cfg.misregistration if settings is None else settings
    names = check_names(s.parameters)
    if not names:
        raise ValueError("settings.parameters is empty: nothing to estimate")
    plane = plane_models(cfg).get(measured.dm)
    if plane is None or plane.kind != "dm":
        raise BadMeasurement(f"measured interaction {measured.wfs}/{measured.dm}: not a DM")
    geom = wfs_geometry(cfg, measured.wfs, measured.zenith_angle_deg)
    check_measurement(measured, geom.n_slopes)
    b = modal_basis(cfg, plane) if basis is None else basis
    try:
        p2c = probe_m2c(cfg, plane.name, b, measured.probe_modes)
    except ValueError as exc:
        raise BadMeasurement(f"measured interaction {measured.wfs}/{measured.dm}: {exc}") from exc
    frame = dm_frame(cfg, plane)
    p0 = Misregistration() if initial is None else initial
    m = np.asarray(measured.matrix, dtype=float)
    n_el, n_probes, n_par = m.size, m.shape[1], len(names)

    ms = meta_sensitivity(cfg, geom, plane, p2c, p0, names)
    d = ms.model
    if measured.sign_from_model:  # telemetry: each column's sign is the model's
        m = m * np.where(np.sum(m * d, axis=0) < 0, -1.0, 1.0)
    corr = column_correlations(m, d)
    signal = float(np.mean(corr))
    where = f"measured interaction {measured.wfs}/{measured.dm}"
    if not signal >= s.min_signal_correlation:
        raise BadMeasurement(
            f"{where}: correlation with the model {signal:.3f} < "
            f"{s.min_signal_correlation} (noise, not this DM/WFS, or a mis-registration far "
            "beyond the capture range of the working point)"
        )
    g, r, res = _fit(m, d)
    if not np.all(g > 0):
        raise BadMeasurement(
            f"{where}: probe(s) {[measured.probe_modes[j] for j in np.flatnonzero(~(g > 0))]}"
            " respond with the opposite sign of the model"
        )

    sig = ms.gain_free(d)
    mis, p = p0, vector(p0, names)
    history: list[dict] = []
    recentrings, iterations, converged = 0, 0, False
    valid, reason = True, ""
    for it in range(1, s.max_iterations + 1):
        iterations = it
        step, *_ = np.linalg.lstsq(sig, r, rcond=None)
        if not np.all(np.isfinite(step)):
            valid, reason = False, f"non-finite step at iteration {it}"
            break
        new_p = p + step
        new = with_vector(mis, names, new_p)
        step_pitch = frame.displacement_pitch(new, mis)
        if step_pitch > MAX_STEP_PITCH:  # trust region: a far step is only a direction
            step = step * (MAX_STEP_PITCH / step_pitch)
            new_p = p + step
            new = with_vector(mis, names, new_p)
            step_pitch = frame.displacement_pitch(new, mis)
        total_pitch = frame.displacement_pitch(new, p0)
        entry = {
            "parameters": dict(zip(names, map(float, new_p), strict=True)),
            "step": dict(zip(names, map(float, step), strict=True)),
            "step_pitch": step_pitch,
            "residual": math.nan,
            "recentred": False,
        }
        if step_pitch > s.capture_range_pitch or total_pitch > s.capture_range_pitch:
            history.append(entry)
            valid = False
            reason = (
                f"outside the capture range at iteration {it}: step {step_pitch:.3g} pitch, "
                f"total {total_pitch:.3g} pitch > {s.capture_range_pitch}"
            )
            break
        mis, p = new, new_p
        d = model_matrix(cfg, geom, plane, p2c, mis)
        g, r, new_res = _fit(m, d)
        entry["residual"] = new_res
        history.append(entry)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(r))):
            valid, reason = False, f"non-finite model or gains at iteration {it}"
            break
        if step_pitch < s.convergence_pitch:
            converged = True
            res = new_res
            break
        if new_res > res * (1.0 + DIVERGENCE_GROWTH):
            valid = False
            reason = f"divergence at iteration {it}: relative residual {res:.3g} → {new_res:.3g}"
            res = new_res
            break
        res = new_res
        far = frame.displacement_pitch(mis, ms.working_point)
        if far > s.recentre_beyond_pitch and recentrings < s.max_recentrings:
            ms = meta_sensitivity(cfg, geom, plane, p2c, mis, names)
            recentrings += 1
            entry["recentred"] = True
        sig = ms.gain_free(d)
    if valid and not converged:
        valid = False
        last = history[-1]["step_pitch"] if history else math.nan
        reason = (
            f"no convergence within {s.max_iterations} iterations "
            f"(last step {last:.3g} pitch > {s.convergence_pitch})"
        )

    cov, sigma_norm = _covariance(ms.gain_free(d), r, g, measured.noise_rms, n_el, n_probes, n_par)
    if valid and not np.all(np.isfinite(cov)):
        valid, reason = False, "parameters not separable by these probes (singular ΣᵀΣ)"
    return PairEstimate(
        wfs=measured.wfs,
        dm=measured.dm,
        parameters=names,
        misregistration=mis,
        covariance=cov,
        valid=valid,
        reason=reason,
        converged=converged,
        iterations=iterations,
        recentrings=recentrings,
        optical_gains=np.asarray(g, dtype=float),
        history=tuple(history),
        signal_correlation=signal,
        residual_rms=float(np.sqrt(np.mean(r**2))) if np.all(np.isfinite(r)) else math.nan,
        chi2_per_dof=_chi2_per_dof(r, g, measured.noise_rms, n_el, n_probes, n_par),
    )


def _chi2_per_dof(r, g, noise_rms, n_el: int, n_probes: int, n_par: int) -> float | None:
    """Σ ((m − g d) / σ)² / dof over the final fit (``None`` without a stated noise)."""
    dof = n_el - n_par - n_probes
    if noise_rms is None or not noise_rms > 0 or dof <= 0 or not np.all(np.isfinite(r)):
        return None
    resid = r * np.repeat(g, n_el // n_probes)  # back to measurement units, probe by probe
    return float(resid @ resid) / (noise_rms**2 * dof)


def _covariance(
    sig: np.ndarray,
    r: np.ndarray,
    g: np.ndarray,
    noise_rms: float | None,
    n_el: int,
    n_probes: int,
    n_par: int,
) -> tuple[np.ndarray, float]:
    """Parameter covariance (SI) and the per-element noise σ in gain-normalised units."""
    nan = np.full((n_par, n_par), np.nan)
    a = sig.T @ sig
    if not (np.all(np.isfinite(a)) and np.linalg.cond(a) < 1e12):
        return nan, math.nan
    ainv = np.linalg.inv(a)
    if noise_rms is not None:
        w = np.repeat((noise_rms / g) ** 2, n_el // n_probes)  # vec order: probe by probe
        cov = ainv @ (sig.T * w) @ sig @ ainv
        return 0.5 * (cov + cov.T), float(noise_rms)
    dof = n_el - n_par - n_probes
    if dof <= 0 or not np.all(np.isfinite(r)):
        return nan, math.nan
    s2 = float(r @ r) / dof
    return s2 * ainv, math.sqrt(s2)
