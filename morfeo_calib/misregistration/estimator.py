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
   ``⟨m_j, d_j⟩ / (|m_j| |d_j|)`` must reach ``settings.min_signal_correlation``, every
   probe's signal over its stated noise ``g_j |d_j| / σ_j`` (:func:`probe_snr`) must
   reach ``settings.min_probe_snr`` and every gain must be positive, else
   :class:`BadMeasurement` (pure noise, a noise-only column, the wrong DM or WFS, a sign
   error) — never an estimate;
3. weighted chord iterations ``Δp = (Σᵀ A Σ)⁻¹ Σᵀ A vec(m/g(p) − d(p))``: ``A`` the
   Huber IRLS weights over the element variances (**Weights** below), the model and the
   gains re-evaluated at every estimate, ``Σ`` kept; a step that would displace the DM
   by more than :data:`MAX_STEP_PITCH` is shortened to about that (a trust region: far
   from the working point the linear step is a direction, not a distance — a 1.16-pitch
   truth whose first full step overshoots to 1.55 pitch is walked to in 5 iterations;
   practical capture range ~1.25 pitch on mini's M4);
4. re-centring: ``Σ`` is recomputed at the current estimate (at most
   ``settings.max_recentrings`` times, default 4) when the estimate lies more than
   ``settings.recentre_beyond_pitch`` from the working point
   (:func:`~morfeo_calib.misregistration.metric.displacement_pitch`);
5. convergence when a step displaces the DM by less than ``settings.convergence_pitch``;
   if ``Σ`` was then computed more than :data:`POLISH_PITCH` away, it is recomputed at
   the estimate and the iterations resume once (the fixed point and the covariance are
   then Gauss–Newton's at the estimate, not a stale chord's).

**Weights.** Element ``(i, j)`` has the variance ``s_j² = σ_j²/g_j² + (f·rms(d_j))²``
(gain-normalised units): ``σ_j`` the stated noise of probe ``j``
(:meth:`~morfeo_calib.misregistration.measurement.MeasuredInteraction.noise_per_probe`;
without one the robust scale of the column's residual), ``f`` =
``settings.model_error_floor``; Huber weights ``min(1, c/|z|)`` (``c`` =
``settings.huber_sigma``) on ``z = r/s``, gains included (:func:`_fit`).

An estimate is returned invalid (``valid=False`` with every reason; nothing raised) for
a step, or a total displacement from ``initial``, beyond ``settings.capture_range_pitch``;
non-finite values; a divergence (the relative residual grows by more than
:data:`DIVERGENCE_GROWTH` from one iteration to the next); parameters the probes cannot
separate (singular ``ΣᵀΣ``); no convergence within ``settings.max_iterations``; an
element beyond ``settings.max_outlier_sigma``; χ²/dof (``Σ z² / dof``, with the stated
noise and the model-error floor) above the upper bound of
:func:`~morfeo_calib.misregistration.verdict.chi2_bounds`; χ²/dof against the stated
noise alone below its lower bound (an overstated noise); a probe below
``settings.min_probe_snr`` at the estimate.

**Noise statement.** ``noise_rms`` absent: the weights use the residual's robust scale,
the χ² test cannot be made (the residual would define its own noise) and the estimate
is returned ``unverified`` (``PairEstimate.unverified``; ``build`` does not apply it
unless accepted). ``noise_rms = 0`` is a statement (noise-free data, e.g. the runner
with ``--no-noise``): the residual is judged against the model-error floor alone (with
``model_error_floor = 0`` any residual above rounding fails); the lower bound is not
tested then.

Uncertainty: to first order the gain normalisation leaves the noise of each column
orthogonal to its model (``r_j ≈ (I − P_{d_j}) n_j / g_j``), so with ``a² = w/s²`` the
covariance is the sandwich ``(ΣᵀA Σ)⁻¹ Σᵀ A N A Σ (ΣᵀAΣ)⁻¹``, ``N = σ_j²/g_j²`` the noise
alone (:func:`_covariance`; spread / reported σ 0.96–1.0 in
tests/unit/misregistration/test_estimator_calibration.py), plus the **model error**
``diag(b²)``: ``settings.model_bias_pitch`` per parameter as DM displacement (shifts
``b·pitch``, the others ``b·pitch/r_max``) — the bias between this model and the
runner's independent one, which the noise does not average away (without it 43 % of
magnification errors fell within 1σ, and a noise-free 1σ was 7–31× too small; with it
~70 % over random mis-registrations, tests/integration/test_sprint_coverage.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
from morfeo_calib.misregistration.verdict import chi2_bounds, huber_weights, outliers, robust_scale
from morfeo_calib.modes.planes import ModalBasis, modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

#: Relative growth of the fit residual between two iterations that counts as divergence.
DIVERGENCE_GROWTH = 0.2
#: Largest DM displacement [pitch] of one iteration's step (trust region, step 3).
MAX_STEP_PITCH = 0.5
#: After convergence, Σ is recomputed at the estimate (and the iterations resumed) when the
#: sensitivity's working point is farther than this [pitch]: the covariance is then that
#: of Gauss–Newton at the estimate, not of a chord method with a stale Σ.
POLISH_PITCH = 0.02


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


@dataclass(frozen=True, eq=False)
class _Fit:
    """One robust fit of the gains at a model ``d`` (module docstring, "Weights")."""

    g: np.ndarray  # per-probe gains (n_probes,)
    r: np.ndarray  # gain-normalised residual m/g − d (n_slopes, n_probes)
    noise: np.ndarray  # per-probe noise σ_j / |g_j| in gain-normalised units
    s: np.ndarray  # per-probe σ with the model-error floor, gain-normalised
    w: np.ndarray  # Huber weights (n_slopes, n_probes)

    @property
    def z(self) -> np.ndarray:
        return self.r / self.s[None, :]

    def sqrt_weights(self) -> np.ndarray:
        """``√w / s`` per element in vec order (probe by probe)."""
        return vec(np.sqrt(self.w) / self.s[None, :])

    def norm(self) -> float:
        """Robust weighted residual norm ``√Σ w z²``."""
        return float(np.sqrt(np.sum(self.w * self.z**2)))


def _fit(
    m: np.ndarray,
    d: np.ndarray,
    sigma: np.ndarray | None,
    floor: float,
    huber: float,
    n_irls: int = 3,
) -> _Fit:
    """Gains and residual at the model ``d``, by Huber IRLS (``n_irls`` passes).

    ``sigma``: the stated per-probe noise [rad/m] (``None``: the robust scale of each
    column's residual); ``floor``: model-error floor relative to the RMS of each model
    column."""
    w = np.ones_like(m)
    rms_d = np.sqrt(np.mean(d**2, axis=0))
    for _ in range(n_irls):
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.einsum("ij,ij,ij->j", w, m, d) / np.einsum("ij,ij,ij->j", w, d, d)
            r = m / g[None, :] - d
            noise = robust_scale(r) if sigma is None else sigma / np.abs(g)
        s = np.sqrt(noise**2 + (floor * rms_d) ** 2)
        s = np.maximum(s, 1e-12 * rms_d)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(s))):
            break
        w = huber_weights(r / s[None, :], huber)
    return _Fit(g, r, noise, s, w)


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

    sigma = measured.noise_per_probe()  # None: no statement; 0 is a statement (noise-free)
    floor, huber = float(s.model_error_floor), float(s.huber_sigma)
    where = f"measured interaction {measured.wfs}/{measured.dm}"

    ms = meta_sensitivity(cfg, geom, plane, p2c, p0, names)
    d = ms.model
    if measured.sign_from_model:  # telemetry: each column's sign is the model's
        m = m * np.where(np.sum(m * d, axis=0) < 0, -1.0, 1.0)
    corr = column_correlations(m, d)
    signal = float(np.mean(corr))
    if not signal >= s.min_signal_correlation:
        raise BadMeasurement(
            f"{where}: correlation with the model {signal:.3f} < "
            f"{s.min_signal_correlation} (noise, not this DM/WFS, or a mis-registration far "
            "beyond the capture range of the working point)"
        )
    fit = _fit(m, d, sigma, 0.0, huber)
    snr = probe_snr(fit, d)
    weak = np.flatnonzero(~(np.abs(snr) >= s.min_probe_snr))
    if weak.size and sigma is not None:  # without a stated noise: tested at the estimate
        raise BadMeasurement(
            f"{where}: probe(s) {[measured.probe_modes[j] for j in weak]} carry no signal "
            f"above their noise (signal/noise {np.round(snr[weak], 2).tolist()} < "
            f"{s.min_probe_snr:g})"
        )
    if not np.all(fit.g > 0):
        raise BadMeasurement(
            f"{where}: probe(s) "
            f"{[measured.probe_modes[j] for j in np.flatnonzero(~(fit.g > 0))]}"
            " respond with the opposite sign of the model"
        )
    fit = _fit(m, d, sigma, floor, huber)
    res = float(np.linalg.norm(fit.r) / np.linalg.norm(d))

    sig = ms.gain_free(d)
    mis, p = p0, vector(p0, names)
    history: list[dict] = []
    recentrings, iterations, converged, polished = 0, 0, False, False
    valid, reason = True, ""
    for it in range(1, s.max_iterations + 1):
        iterations = it
        a = fit.sqrt_weights()
        step, *_ = np.linalg.lstsq(sig * a[:, None], vec(fit.r) * a, rcond=None)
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
        fit = _fit(m, d, sigma, floor, huber)
        new_res = float(np.linalg.norm(fit.r) / np.linalg.norm(d))
        entry["residual"] = new_res
        history.append(entry)
        if not (np.all(np.isfinite(fit.g)) and np.all(np.isfinite(fit.r))):
            valid, reason = False, f"non-finite model or gains at iteration {it}"
            break
        far = frame.displacement_pitch(mis, ms.working_point)
        if step_pitch < s.convergence_pitch:
            if far > POLISH_PITCH and not polished:
                # converged with a stale Σ: recompute it at the estimate and go on
                ms = meta_sensitivity(cfg, geom, plane, p2c, mis, names)
                polished = True
                entry["recentred"] = True
                sig = ms.gain_free(d)
                res = new_res
                continue
            converged = True
            res = new_res
            break
        if new_res > res * (1.0 + DIVERGENCE_GROWTH):
            valid = False
            reason = f"divergence at iteration {it}: residual {res:.3g} → {new_res:.3g}"
            res = new_res
            break
        res = new_res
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

    n_el, n_probes, n_par = m.size, m.shape[1], len(names)
    dof = n_el - n_par - n_probes
    cov = _covariance(ms.gain_free(d), fit, n_par)
    bias = frame.pitch_std(names, s.model_bias_pitch)
    cov = cov + np.diag(bias**2)  # the model error (module docstring, "Uncertainty")
    chi2 = _chi2_per_dof(fit, dof) if sigma is not None else None
    lower, limit = chi2_bounds(dof, s.max_chi2_sigma)
    chi2_noise = None
    if sigma is not None and np.all(sigma > 0):
        chi2_noise = _chi2_per_dof(fit, dof, noise_only=True)
    n_out, z_max, at = outliers(fit.z, s.max_outlier_sigma)
    problems = []
    snr = probe_snr(_fit(m, d, sigma, 0.0, huber), d)
    weak = np.flatnonzero(~(snr >= s.min_probe_snr))
    if weak.size:
        problems.append(
            f"probe(s) {[measured.probe_modes[j] for j in weak]} carry no signal above "
            f"their noise at the estimate (signal/noise {np.round(snr[weak], 2).tolist()} "
            f"< {s.min_probe_snr:g})"
        )
    if n_out:
        problems.append(
            f"{n_out} measured element(s) beyond {s.max_outlier_sigma:g} σ of the fit "
            f"(largest {z_max:.3g} σ at slope {at[0]} of probe mode "
            f"{measured.probe_modes[at[1]]}): corrupted data, or a model error far above the noise"
        )
    if chi2 is not None and not chi2 <= limit:
        problems.append(
            f"χ²/dof {chi2:.4g} > {limit:.4g} against the stated noise with a model-error "
            f"floor of {floor:g}: the model does not explain the measurement (a parameter "
            "not estimated, e.g. an anamorphosis, a wrong WFS or elevation label)"
        )
    if chi2_noise is not None and not chi2_noise >= lower:
        problems.append(
            f"χ²/dof {chi2_noise:.4g} against the stated noise alone < {lower:.4g}: the "
            "residual scatters less than the stated noise_rms says — an overstated noise "
            "(it would hide a model error)"
        )
    unverified = (
        None
        if sigma is not None
        else "no noise statement (noise_rms): the χ² test cannot tell a model error from noise"
    )
    if valid and not np.all(np.isfinite(cov)):
        valid, reason = False, "parameters not separable by these probes (singular ΣᵀΣ)"
    if problems:
        valid, reason = False, "; ".join(([reason] if reason else []) + problems)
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
        optical_gains=np.asarray(fit.g, dtype=float),
        history=tuple(history),
        signal_correlation=signal,
        residual_rms=float(np.sqrt(np.mean(fit.r**2))) if np.all(np.isfinite(fit.r)) else math.nan,
        chi2_per_dof=chi2,
        chi2_limit=limit if sigma is not None else None,
        chi2_noise_per_dof=chi2_noise,
        chi2_lower=lower if chi2_noise is not None else None,
        unverified=unverified,
        probe_snr=np.asarray(snr, dtype=float),
        outliers=n_out,
        max_abs_z=z_max,
    )


def probe_snr(fit: _Fit, d: np.ndarray) -> np.ndarray:
    """Signal over noise of each probe column: ``g_j |d_j| / σ_j`` — the projection of the
    measured column on its model over the noise of that projection (≈ N(0, 1) for a
    column of noise only)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sign(fit.g) * np.linalg.norm(d, axis=0) / fit.noise


def _chi2_per_dof(fit: _Fit, dof: int, noise_only: bool = False) -> float | None:
    """Σ z² / dof of the final fit (z: residual over noise ⊕ model-error floor, or over
    the noise alone with ``noise_only``)."""
    if dof <= 0 or not np.all(np.isfinite(fit.r)):
        return None
    z = fit.r / fit.noise[None, :] if noise_only else fit.z
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return float(np.sum(z**2)) / dof


def _covariance(sig: np.ndarray, fit: _Fit, n_par: int) -> np.ndarray:
    """Parameter covariance (SI) of the weighted least squares at the final fit:
    ``A⁻¹ (Σᵀ diag(a⁴ σ²) Σ) A⁻¹`` with ``A = Σᵀ diag(a²) Σ``, ``a = √w / s`` and ``σ``
    the noise alone (gain-normalised) — the sandwich form, exact for any weights."""
    nan = np.full((n_par, n_par), np.nan)
    a2 = fit.sqrt_weights() ** 2
    if not (np.all(np.isfinite(sig)) and np.all(np.isfinite(a2))):
        return nan
    amat = (sig.T * a2) @ sig
    if not (np.all(np.isfinite(amat)) and np.linalg.cond(amat) < 1e12):
        return nan
    ainv = np.linalg.inv(amat)
    noise2 = vec(np.broadcast_to(fit.noise[None, :] ** 2, fit.r.shape))
    b = (sig.T * (a2**2 * noise2)) @ sig
    cov = ainv @ b @ ainv
    return 0.5 * (cov + cov.T)
