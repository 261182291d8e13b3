"""Noise of a windowed centre of gravity (CoG) on a pixelated Gaussian spot (NGS WFSs).

The NGS slope computers (seed Sec. "NGS WFS Slope Calculation") compute the CoG in a
small fixed window of ``n × n`` pixels centred on the spot, not over the whole detector
(LOWFS: ~258 px across), so only the window's pixels carry read and sky noise.

Model (per axis; x shown, y identical by symmetry)
    * Pixels of angular size ``p`` [rad]; window of ``n`` pixels per side centred on the
      spot: pixel centres ``u_k = (k − (n−1)/2)·p``, ``k = 0…n−1`` (odd ``n``: the spot
      sits on a pixel centre; even ``n``: on a pixel corner).
    * Spot: circular Gaussian of standard deviation ``σ = FWHM/(2√(2 ln 2))`` [rad],
      ``N`` photo-electrons per frame in total; the fraction in pixel column ``k`` is
      ``f_k = Φ((u_k + p/2)/σ) − Φ((u_k − p/2)/σ)``, pixel ``(i, j)`` holds
      ``n_ij = N f_i f_j``; the window holds ``N_w = N F²``, ``F = Σ f_k``.
    * Each pixel's signal ``I_ij`` has variance ``n_ij + b + σ_e²``: photon (Poisson),
      sky (Poisson of the mean sky ``b`` [e⁻/pixel/frame], subtracted) and read noise
      ``σ_e`` [e⁻ RMS/pixel]; third cumulant ``n_ij + b`` (the Poisson parts).
    * Raw CoG ``c = Σ u_i I_ij / Σ I_ij`` [rad]. With ``A = Σ u_i δI_ij`` and
      ``β = Σ δI_ij`` (``Cov(A, β) = 0`` by symmetry), to second order in ``β/N_w``::

          Var c = Var A / N_w² · (1 + 3 Var β / N_w²) − 2 Σ u_i² κ₃,ij / N_w³

      with ``Var A = Σ u_i² (n_ij + b + σ_e²)`` and ``Var β = Σ (n_ij + b + σ_e²)``.
      The first term alone is the usual first-order (Rousset 1999) form: for an
      untruncated, well-sampled spot and no read noise it is ``(σ² + p²/12)/N``. The
      relative correction ``3 Var β/N_w² − 2 Σu²κ₃/(Var A · N_w)`` is capped at
      ``3/MIN_FLUX_SNR²``, its value at the validity floor: below the floor the series
      diverges (heavy tails), the capped value is a lower bound and stays continuous.
    * CoG gain (response to a small spot shift δ): ``g = dE[c]/dδ = Σ_k u_k f_k'/F``
      with ``f_k' = [φ((u_k − p/2)/σ) − φ((u_k + p/2)/σ)]/σ`` (``g → 1`` for a large
      window; ``< 1`` for a truncating one).
    * The slopes the reconstructors see are calibrated to the true tilt (the interaction
      model has unit CoG gain), so their noise variance is ``Var c / g²`` [rad²].

Units: angles in rad, counts in photo-electrons per frame, variances in rad².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
#: Denominator SNR above which the second-order variance holds (module docstring).
MIN_FLUX_SNR = 4.0


@dataclass(frozen=True)
class WindowedCoG:
    """Noise of one windowed CoG per axis.

    ``raw_variance`` [rad²] of the CoG as computed in the window, ``gain`` its response
    to a spot shift [1], ``variance = raw_variance / gain²`` [rad²] of the calibrated
    slope; ``photon``, ``sky``, ``read`` [rad², calibrated] the first-order parts;
    ``window_photons`` ``N_w`` [e⁻] in the window; ``flux_snr = N_w / √Var β`` the
    signal-to-noise ratio of the CoG's denominator (the window's total counts): the
    expansion holds for ``flux_snr`` above about :data:`MIN_FLUX_SNR`; below it the CoG's
    denominator nears zero in some frames and its variance has heavy tails (an RTC
    thresholds or drops such frames; the model's value is then a lower bound).
    """

    raw_variance: float
    gain: float
    photon: float
    sky: float
    read: float
    window_photons: float
    flux_snr: float

    @property
    def variance(self) -> float:
        return self.raw_variance / self.gain**2


def pixel_centres(window_pixels: int, pixel_rad: float) -> np.ndarray:
    """Pixel-centre offsets ``u_k`` [rad] of a window centred on the spot."""
    if window_pixels < 1:
        raise ValueError(f"window must have at least one pixel, got {window_pixels}")
    return (np.arange(window_pixels) - (window_pixels - 1) / 2.0) * pixel_rad


def pixel_fractions(window_pixels: int, pixel_rad: float, sigma_rad: float) -> np.ndarray:
    """Fraction ``f_k`` of a centred Gaussian's flux in each pixel column of the window."""
    u = pixel_centres(window_pixels, pixel_rad)
    return ndtr((u + pixel_rad / 2) / sigma_rad) - ndtr((u - pixel_rad / 2) / sigma_rad)


def windowed_cog_noise(
    n_photons: float,
    spot_fwhm_rad: float,
    pixel_rad: float,
    window_pixels: int,
    read_noise_e: float,
    sky_e_per_pixel: float = 0.0,
) -> WindowedCoG:
    """Windowed-CoG noise of a centred Gaussian spot (module docstring).

    ``n_photons``: photo-electrons of the whole spot per frame; ``sky_e_per_pixel``: mean
    sky photo-electrons per pixel per frame (subtracted, its Poisson noise remains).
    """
    if not n_photons > 0:
        raise ValueError(f"photon count must be positive, got {n_photons}")
    if not (spot_fwhm_rad > 0 and pixel_rad > 0):
        raise ValueError("spot FWHM and pixel scale must be positive")
    if read_noise_e < 0 or sky_e_per_pixel < 0:
        raise ValueError("read noise and sky must be non-negative")
    sig = spot_fwhm_rad * FWHM_TO_SIGMA
    u = pixel_centres(window_pixels, pixel_rad)
    f = pixel_fractions(window_pixels, pixel_rad, sig)
    big_f = float(f.sum())
    n_w = n_photons * big_f**2
    n = window_pixels
    su2 = float(np.sum(u * u))  # Σ_k u_k² over one row
    m2 = float(np.sum(u * u * f))  # Σ_k u_k² f_k
    # Σ_ij u_i² n_ij = N M2 F;  Σ_ij u_i² (b + σ_e²) = n Σ u² (b + σ_e²)
    var_a_ph = n_photons * m2 * big_f
    var_a_sky = n * su2 * sky_e_per_pixel
    var_a_ron = n * su2 * read_noise_e**2
    var_a = var_a_ph + var_a_sky + var_a_ron
    var_b = n_w + n * n * (sky_e_per_pixel + read_noise_e**2)
    kappa3 = var_a_ph + var_a_sky
    # relative second-order correction, held at its value at the validity floor below it
    corr = 3.0 * var_b / n_w**2 - 2.0 * kappa3 / (var_a * n_w)
    raw = var_a / n_w**2 * (1.0 + min(corr, 3.0 / MIN_FLUX_SNR**2))
    dens = lambda x: np.exp(-0.5 * (x / sig) ** 2) / math.sqrt(2 * math.pi)  # noqa: E731
    df = (dens(u - pixel_rad / 2) - dens(u + pixel_rad / 2)) / sig
    gain = float(np.sum(u * df) / big_f)
    if not gain > 0:
        raise ValueError(
            f"a {window_pixels}-pixel window does not respond to spot motion "
            f"(FWHM {spot_fwhm_rad / pixel_rad:.3g} px)"
        )
    g2 = gain * gain * n_w**2
    return WindowedCoG(
        raw_variance=float(raw),
        gain=gain,
        photon=var_a_ph / g2,
        sky=var_a_sky / g2,
        read=var_a_ron / g2,
        window_photons=float(n_w),
        flux_snr=float(n_w / math.sqrt(var_b)),
    )


def default_window_pixels(spot_fwhm_rad: float, pixel_rad: float, max_pixels: int) -> int:
    """Default window side [pixels]: ``clip(ceil(2·FWHM/p), 2, max_pixels)`` — a window
    of about two FWHM around the spot (seed: "restricted to only a few pixels"), the
    rule the runner's slope noise uses."""
    n = math.ceil(2.0 * spot_fwhm_rad / pixel_rad - 1e-9)
    return int(min(max(n, 2), max(2, max_pixels)))
