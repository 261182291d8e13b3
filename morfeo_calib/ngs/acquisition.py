"""NGS acquisition: the "mega-spot" of the co-added subapertures fitted by a 2-D Moffat.

Seed Sec. "Natural Guide Star Acquisition": the Ref WFS integrates 1 s; the frames of all
valid subapertures are co-added (in the visible the seeing halo dominates each spot, the
differential aberrations between subapertures are much smaller, so the spots overlap)
and the sum is fitted by a constant sky plus a 2-D Moffat profile

    I(x, y) = s + F · (β − 1) / (π α²) · [1 + ((x − x₀)² + (y − y₀)²) / α²]^(−β),

``FWHM = 2α √(2^{1/β} − 1)``, each pixel's value the profile averaged over the pixel
(3 × 3 samples); ``β`` is held at the Kolmogorov halo's 4.765 (Trujillo et al. 2001) unless
asked free. The fit is a weighted least squares (:func:`scipy.optimize.least_squares`,
trust region) with the pixel variance of the current model (Poisson) plus the co-added
read noise, started from the peak of the image smoothed by the expected seeing.

A fit is **valid** when the optimiser converged, the centre lies inside the frame by at
least one FWHM/2, the flux's signal-to-noise (the fitted profile as a matched filter,
:func:`matched_filter_snr`) reaches
:data:`MIN_FLUX_SNR`, the FWHM lies within a factor :data:`FWHM_RANGE` of the expected
one and the reduced χ² is below :data:`MAX_REDUCED_CHI2`; otherwise it says which test
failed and carries no centre — a fit never returns its initial guess as a result.
Coordinates are in pixels from the frame's centre (pixel ``(n−1)/2`` is 0), x along
columns, y along rows.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Smallest flux signal-to-noise of a valid acquisition.
MIN_FLUX_SNR = 5.0
#: The fitted FWHM must lie within [expected / r, expected · r].
FWHM_RANGE = 3.0
#: Largest reduced χ² of a valid fit.
MAX_REDUCED_CHI2 = 3.0
#: Kolmogorov seeing halo's Moffat index (Trujillo et al. 2001): the starting β.
BETA_KOLMOGOROV = 4.765

_SUB = (np.arange(3) - 1.0) / 3.0  # 3 × 3 samples per pixel


def moffat_image(shape, x0, y0, flux, alpha, beta, sky) -> np.ndarray:
    """The model image: sky + Moffat, averaged over 3 × 3 samples per pixel."""
    ny, nx = shape
    yc = np.arange(ny) - (ny - 1) / 2.0
    xc = np.arange(nx) - (nx - 1) / 2.0
    out = np.zeros(shape)
    norm = flux * (beta - 1.0) / (math.pi * alpha**2)
    for dy in _SUB:
        for dx in _SUB:
            r2 = ((xc[None, :] + dx - x0) ** 2 + (yc[:, None] + dy - y0) ** 2) / alpha**2
            out += norm * (1.0 + r2) ** (-beta)
    return sky + out / _SUB.size**2


def fwhm_of(alpha: float, beta: float) -> float:
    """Moffat FWHM [pixels]."""
    return 2.0 * alpha * math.sqrt(2.0 ** (1.0 / beta) - 1.0)


@dataclass(frozen=True)
class SpotFit:
    """Outcome of :func:`fit_spot`: ``valid`` with the centre [pixels], its 1σ, flux [e⁻],
    FWHM [pixels], sky [e⁻/pixel], β, reduced χ² and the flux SNR, or ``valid`` false
    with ``reason`` and no centre."""

    valid: bool
    reason: str
    x: float | None = None
    y: float | None = None
    sigma_x: float | None = None
    sigma_y: float | None = None
    flux: float | None = None
    fwhm: float | None = None
    sky: float | None = None
    beta: float | None = None
    reduced_chi2: float | None = None
    flux_snr: float | None = None
    evaluations: int = 0

    def to_json(self) -> dict:
        return asdict(self)


def _smoothed_peak(image: np.ndarray, sigma_px: float) -> tuple[float, float]:
    from scipy.ndimage import gaussian_filter

    # zero beyond the frame (not replicated edges, whose smoothing averages fewer pixels
    # and so peaks on noise), and the peak searched away from the edges
    sm = gaussian_filter(image - np.median(image), max(sigma_px, 0.5), mode="constant")
    b = max(1, int(round(sigma_px)))
    inner = np.full(sm.shape, -np.inf)
    inner[b:-b, b:-b] = sm[b:-b, b:-b]
    iy, ix = np.unravel_index(int(np.argmax(inner)), sm.shape)
    ny, nx = image.shape
    return float(ix - (nx - 1) / 2.0), float(iy - (ny - 1) / 2.0)


def fit_spot(image: np.ndarray, expected_fwhm_px: float, read_noise_e: float = 0.0,
             beta: float | None = BETA_KOLMOGOROV) -> SpotFit:  # fmt: skip
    """Fit sky + Moffat to a co-added frame ``image`` [e⁻] (module docstring); the read
    noise is that of the co-added pixel [e⁻ RMS]. ``beta``: the Moffat index held fixed
    (default: the Kolmogorov halo's; with it free the flux trades against the wings and
    the sky, and the flux SNR of a faint star loses its meaning), ``None`` to fit it."""
    from scipy.optimize import least_squares

    img = np.asarray(image, float)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        return SpotFit(False, "the frame is not a finite 2-D image")
    ny, nx = img.shape
    x_start, y_start = _smoothed_peak(img, expected_fwhm_px / 2.355)
    sky0 = float(np.median(img))
    flux0 = max(float(np.sum(img - sky0)), 1.0)
    alpha0 = expected_fwhm_px / (2.0 * math.sqrt(2.0 ** (1.0 / BETA_KOLMOGOROV) - 1.0))
    free_beta = beta is None
    b0 = BETA_KOLMOGOROV if beta is None else float(beta)
    half = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0])
    p0 = np.array([x_start, y_start, flux0, alpha0, sky0] + ([b0] if free_beta else []))
    # the width is bounded to the physical range of the verdict (a fit that widens its
    # spot into the sky's noise is not a star)
    lo = [-half[0], -half[1], 1e-6, alpha0 / FWHM_RANGE, -np.inf] + ([1.05] if free_beta else [])
    hi = [half[0], half[1], np.inf, alpha0 * FWHM_RANGE, np.inf] + ([20.0] if free_beta else [])

    def unpack(p):
        return p[0], p[1], p[2], p[3], (p[5] if free_beta else b0), p[4]

    def resid(p):
        m = moffat_image(img.shape, *unpack(p))
        var = np.maximum(m, 1.0) + read_noise_e**2
        return ((img - m) / np.sqrt(var)).ravel()

    # first the position, flux and sky at the expected width, then everything: the width
    # is poorly constrained until the centre has been found
    fixed_alpha = np.array([True, True, True, False, True] + [False] * free_beta)

    def resid_fixed(q):
        p = p0.copy()
        p[fixed_alpha] = q
        return resid(p)

    first = least_squares(resid_fixed, p0[fixed_alpha], method="trf", x_scale="jac",
                          bounds=(np.asarray(lo)[fixed_alpha], np.asarray(hi)[fixed_alpha]),
                          max_nfev=200)  # fmt: skip
    p1 = p0.copy()
    p1[fixed_alpha] = first.x
    sol = least_squares(resid, p1, bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=400)
    sol.nfev += first.nfev
    x, y, flux, alpha, beta_fit, sky = unpack(sol.x)
    dof = img.size - p0.size
    chi2 = float(np.sum(sol.fun**2)) / max(dof, 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * max(chi2, 1.0)
        sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sig = np.full(p0.size, np.inf)
    fwhm = fwhm_of(alpha, beta_fit)
    snr = matched_filter_snr(img, (x, y, flux, alpha, beta_fit, sky), read_noise_e)
    result: dict[str, Any] = {
        "x": float(x), "y": float(y), "sigma_x": float(sig[0]), "sigma_y": float(sig[1]),
        "flux": float(flux), "fwhm": float(fwhm), "sky": float(sky), "beta": float(beta_fit),
        "reduced_chi2": chi2, "flux_snr": snr, "evaluations": int(sol.nfev),
    }  # fmt: skip
    reason = _verdict(sol, x, y, half, fwhm, expected_fwhm_px, snr, chi2, p0)
    if reason:
        return SpotFit(False, reason, flux_snr=snr, reduced_chi2=chi2, evaluations=int(sol.nfev))
    return SpotFit(True, "", **result)


def matched_filter_snr(image: np.ndarray, params, read_noise_e: float) -> float:
    """Signal-to-noise of the star's flux measured with the fitted profile as a matched
    filter at the fitted sky: ``F̂/σ_F`` with ``F̂ = Σ w (I − s) ψ / Σ w ψ²``,
    ``σ_F = (Σ w ψ²)^{-1/2}``, ``ψ`` the unit-flux profile, ``w`` = 1/variance."""
    x, y, flux, alpha, beta, sky = params
    psi = moffat_image(image.shape, x, y, 1.0, alpha, beta, 0.0)
    w = 1.0 / (np.maximum(sky + flux * psi, 1.0) + read_noise_e**2)
    info = float(np.sum(w * psi**2))
    if info <= 0.0:
        return 0.0
    return float(np.sum(w * (image - sky) * psi) / info * math.sqrt(info))


def _verdict(sol, x, y, half, fwhm, expected, snr, chi2, p0) -> str:
    """Why the fit is not a valid acquisition (empty when it is)."""
    if not sol.success:
        return f"the fit did not converge ({sol.message})"
    if np.allclose(sol.x, p0, rtol=1e-9, atol=1e-12):
        return "the fit did not move from its initial guess"
    if snr < MIN_FLUX_SNR:
        return f"star too faint: flux SNR {snr:.2f} < {MIN_FLUX_SNR:g}"
    if not (expected / FWHM_RANGE <= fwhm <= expected * FWHM_RANGE):
        return (
            f"FWHM {fwhm:.2f} px outside [{expected / FWHM_RANGE:.2f}, {expected * FWHM_RANGE:.2f}]"
        )
    edge = fwhm / 2.0
    if abs(x) > half[0] - edge or abs(y) > half[1] - edge:
        return f"centre ({x:.2f}, {y:.2f}) px within half a FWHM of the frame's edge"
    if chi2 > MAX_REDUCED_CHI2:
        return f"reduced χ² {chi2:.2f} > {MAX_REDUCED_CHI2:g}: the image is not a Moffat spot"
    return ""


@dataclass(frozen=True)
class AcquisitionStatistics:
    """Centre errors over draws: the RMS radial error of the valid fits [pixels and
    arcsec] and per axis [pixels], the fraction of draws whose star lands inside the LO
    WFS field (|error| < fov/2; an invalid fit does not), the fraction of valid fits, and
    the verdict (``acquired`` or ``too faint``)."""

    r_mag: float
    draws: int
    valid_fraction: float
    rms_error_px: float
    rms_error_per_axis_px: float
    rms_error_arcsec: float
    inside_lo_field_fraction: float
    lo_fov_arcsec: float
    verdict: str

    def to_json(self) -> dict:
        return asdict(self)


def acquisition_statistics(model, r_mag: float, draws: int, lo_fov_arcsec: float,
                           seed: int = 0, offset_range_arcsec: float = 1.0,
                           min_valid_fraction: float = 0.9) -> AcquisitionStatistics:  # fmt: skip
    """Acquire a star of R = ``r_mag`` ``draws`` times on the frames of ``model``
    (:class:`~morfeo_calib.runner.ngs_frames.NGSFrameModel`), each time at a position
    drawn uniformly in a disc of ``offset_range_arcsec`` (the pointing's prior). An
    invalid fit counts as an error of the full offset (the star not found). The verdict
    is ``too faint`` when fewer than ``min_valid_fraction`` of the fits are valid."""
    rng = np.random.default_rng(seed)
    pix = model.pixel_scale_arcsec
    fwhm_px, read = model.seeing_fwhm_px, model.coadded_read_noise_e
    errors, inside = [], 0
    for _ in range(draws):
        r, t = offset_range_arcsec * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        truth = np.array([r * math.cos(t), r * math.sin(t)])
        fit = fit_spot(model.coadded(truth, r_mag, rng), fwhm_px, read)
        if fit.valid and fit.x is not None and fit.y is not None:
            err = (fit.x * pix - truth[0], fit.y * pix - truth[1])
            errors.append(err)
            inside += math.hypot(*err) < lo_fov_arcsec / 2.0
    e = np.asarray(errors, float).reshape(-1, 2)
    valid = len(errors) / draws
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(errors) else math.inf
    return AcquisitionStatistics(
        r_mag=float(r_mag),
        draws=int(draws),
        valid_fraction=valid,
        rms_error_px=rms / pix,
        rms_error_per_axis_px=rms / pix / math.sqrt(2.0),
        rms_error_arcsec=rms,
        inside_lo_field_fraction=inside / draws,
        lo_fov_arcsec=float(lo_fov_arcsec),
        verdict="acquired" if valid >= min_valid_fraction else "too faint",
    )
