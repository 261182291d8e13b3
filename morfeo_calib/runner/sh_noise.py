"""Slope noise of the runner's Shack-Hartmann sensors: the simulated truth.

Independent of the reconstructors' noise model. Per subaperture and frame, for a
centre-of-gravity (CoG) centroider on a Gaussian spot, independent Gaussian
realisations (:class:`NoiseModel`).

* photons ``N = F · A_illum · t · τ``: F the photon flux at the telescope [ph s⁻¹ m⁻²]
  — LGS: ``lgs.photons_per_m2_per_s``; NGS: ``F0(band) · 10^(−0.4 m)`` with the zero
  points of :data:`PHOTOMETRIC_BANDS` —, ``A_illum`` the illuminated subaperture area,
  ``t`` the integration time (1/frame rate), τ the WFS throughput;
* photon noise ``σ² = FWHM² / (8 ln 2 · N)`` [rad²] along each spot axis (the variance of
  the mean of N photon positions drawn from a Gaussian of that FWHM; Rousset 1999, in
  Roddier, *Adaptive Optics in Astronomy*, ch. 5; Thomas et al. 2006, MNRAS 371, 323);
* read noise ``σ² = σ_e² · p² · n_⊥ · n_∥(n_∥² − 1)/12 / N²`` [rad²]: the CoG over an
  n_∥ × n_⊥ pixel window of pixel p [rad], each pixel with σ_e electrons rms
  (Rousset 1999; the discrete sum Σ x_i² over n_⊥ rows of n_∥ pixels). The window side
  along an axis is ``clip(ceil(2·FWHM/p), 2, min(pixels_per_subap, fov/p))``, or for an
  NGS WFS the window ``ngs_centroiding.window_pixels`` configures for it;
* LGS elongation: seen from a subaperture at distance b from the launch telescope
  (``config.derived.launch_positions_m``), a sodium layer of thickness ΔH along the
  line of sight (``lgs.sodium_thickness_m`` × airmass, taken as the FWHM of the
  profile) at range H spans the angle ``b/(H − ΔH/2) − b/(H + ΔH/2) ≈ b·ΔH/H²`` along
  the direction from the launch point to the subaperture. Along that direction the spot
  FWHM is ``√(FWHM₀² + ε²)``, across it ``FWHM₀``; the 2 × 2 noise covariance is built in
  the (along, across) frame and rotated into the slope frame, so x and y noise of one
  subaperture correlate;
* spot FWHM₀ (:func:`default_spot_fwhm`): LGS ``√((λ/d)² + (0.98 λ/r0(λ))²)`` with
  ``r0(λ) = r0_los (λ/λ_ref)^(6/5)`` (seeing-limited beacon); NGS ``λ/d`` (the LO and Ref
  spots in closed loop behind the LGS correction, diffraction-limited subapertures).
  Both can be overridden per WFS. No sky background, no excess noise factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig, WavefrontSensor
from morfeo_calib.units import ARCSEC, NM

if TYPE_CHECKING:
    from morfeo_calib.runner.sh_model import SubapertureSampling

#: Planck constant × speed of light [J m].
HC = 6.62607015e-34 * 299792458.0

#: Vega-system zero points: band → (λ_eff [m], FWHM bandwidth Δλ [m], f_λ at m = 0
#: [W m⁻² m⁻¹]). λ_eff and f_λ: Bessell, Castelli & Plez 1998, A&A 333, 231, Table A2
#: (f_λ in 1e-11 erg cm⁻² s⁻¹ Å⁻¹ = 1e-4 W m⁻² m⁻¹); Δλ: Binney & Merrifield 1998,
#: *Galactic Astronomy*, Table 2.1. Photon rate at m = 0: ``f_λ Δλ λ_eff / (h c)``:
#: V 8.7e9, R 9.7e9, I 6.7e9, J 4.1e9, H 2.9e9, K 1.7e9 ph s⁻¹ m⁻².
PHOTOMETRIC_BANDS: dict[str, tuple[float, float, float]] = {
    "V": (545e-9, 88e-9, 363.1e-4),
    "R": (641e-9, 138e-9, 217.7e-4),
    "I": (798e-9, 149e-9, 112.6e-4),
    "J": (1220e-9, 213e-9, 31.47e-4),
    "H": (1630e-9, 307e-9, 11.38e-4),
    "K": (2190e-9, 390e-9, 3.961e-4),
}


def zero_point_photon_rate(band: str) -> float:
    """Photon rate [ph s⁻¹ m⁻²] of a magnitude-0 star in ``band`` (:data:`PHOTOMETRIC_BANDS`)."""
    if band not in PHOTOMETRIC_BANDS:
        raise ValueError(f"no photometric zero point for band {band!r}")
    lam, dlam, f_lam = PHOTOMETRIC_BANDS[band]
    return f_lam * dlam * lam / HC


def ngs_photon_rate(magnitude: float, band: str) -> float:
    """Photon rate [ph s⁻¹ m⁻²] at the telescope of a star of ``magnitude`` in ``band``."""
    return zero_point_photon_rate(band) * 10.0 ** (-0.4 * magnitude)


def cog_photon_noise_variance(fwhm_rad: np.ndarray, n_photons: np.ndarray) -> np.ndarray:
    """Photon-noise CoG variance [rad²] along a Gaussian spot axis of FWHM [rad]."""
    return np.asarray(fwhm_rad) ** 2 / (8.0 * math.log(2.0) * np.asarray(n_photons))


def cog_read_noise_variance(
    read_noise_e: float,
    pixel_rad: float,
    n_along: np.ndarray,
    n_across: np.ndarray,
    n_photons: np.ndarray,
) -> np.ndarray:
    """Read-noise CoG variance [rad²] along an axis of an n_along × n_across window."""
    na = np.asarray(n_along, dtype=float)
    return (
        read_noise_e**2
        * pixel_rad**2
        * np.asarray(n_across, dtype=float)
        * na
        * (na * na - 1.0)
        / 12.0
        / np.asarray(n_photons, dtype=float) ** 2
    )


def cog_window_pixels(fwhm_rad: np.ndarray, pixel_rad: float, max_pixels: int) -> np.ndarray:
    """CoG window side [pixels] along an axis: ``clip(ceil(2·FWHM/p), 2, max_pixels)``."""
    n = np.ceil(2.0 * np.asarray(fwhm_rad) / pixel_rad - 1e-9)
    return np.clip(n, 2, max(2, max_pixels)).astype(int)


def lgs_elongation(
    x: np.ndarray,
    y: np.ndarray,
    launch_xy: tuple[float, float],
    range_m: float,
    thickness_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Elongation FWHM [rad] and its direction [rad, pupil frame] at pupil points (x, y).

    ``thickness_m`` is the sodium layer's extent along the line of sight (module
    docstring); the direction points from the launch position to the point.
    """
    dx = np.asarray(x, dtype=float) - launch_xy[0]
    dy = np.asarray(y, dtype=float) - launch_xy[1]
    b = np.hypot(dx, dy)
    half = 0.5 * thickness_m
    if half >= range_m:
        raise ValueError("sodium layer thicker than twice its range")
    eps = b / (range_m - half) - b / (range_m + half)
    return eps, np.arctan2(dy, dx)


def default_spot_fwhm(
    cfg: SystemConfig, wfs: WavefrontSensor, zenith_angle_deg: float | None = None
) -> float:
    """Intrinsic spot FWHM [rad] of ``wfs`` (module docstring)."""
    lam = wfs.wavelength_nm * NM
    d = cfg.telescope.diameter_m / wfs.n_subap
    diffraction = lam / d
    if wfs.kind != "lgs":
        return diffraction
    lam_ref = cfg.atmosphere.reference_wavelength_nm * NM
    r0 = derived.r0_los_m(cfg, zenith_angle_deg) * (lam / lam_ref) ** 1.2
    return math.hypot(diffraction, 0.98 * lam / r0)


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """Per-subaperture 2 × 2 slope-noise covariance [rad²] in the slope frame.

    ``covariance[k]`` is [[var x, cov xy], [cov xy, var y]] of valid subaperture k;
    ``n_photons`` (n_valid,) the photons per frame behind it.
    """

    covariance: np.ndarray
    n_photons: np.ndarray

    @property
    def n_valid(self) -> int:
        return len(self.covariance)

    def variance(self) -> np.ndarray:
        """Slope variances (2·n_valid,) [rad²]: all x, then all y."""
        return np.concatenate([self.covariance[:, 0, 0], self.covariance[:, 1, 1]])

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One noise realisation (2·n_valid,) [rad] (all x, then all y)."""
        c = self.covariance
        l11 = np.sqrt(c[:, 0, 0])
        l21 = np.divide(c[:, 1, 0], l11, out=np.zeros_like(l11), where=l11 > 0)
        l22 = np.sqrt(np.maximum(c[:, 1, 1] - l21 * l21, 0.0))
        z = rng.standard_normal((2, self.n_valid))
        return np.concatenate([l11 * z[0], l21 * z[0] + l22 * z[1]])


def wfs_noise_model(
    cfg: SystemConfig,
    wfs: WavefrontSensor,
    sampling: SubapertureSampling,
    *,
    zenith_angle_deg: float | None = None,
    integration_time_s: float | None = None,
    spot_fwhm_rad: float | None = None,
    full_window: bool = False,
    window_pixels: int | None = None,
) -> NoiseModel:
    """Photon + read noise of ``wfs`` per subaperture and frame (module docstring);
    ``full_window``: the CoG over the whole ``min(pixels_per_subap, fov/p)`` window along
    both axes (an untruncated centroid, as the Ref gain table assumes) instead of the
    spot-sized window; ``window_pixels``: a given square window (the slope computer's)."""
    t_int = 1.0 / wfs.frame_rate_hz if integration_time_s is None else integration_time_s
    if t_int <= 0:
        raise ValueError("integration time must be positive")
    area = sampling.pitch_m**2 * sampling.illuminated_fraction
    if wfs.kind == "lgs":
        flux = cfg.lgs.photons_per_m2_per_s
    else:
        star = next((s for s in cfg.ngs if s.name == wfs.source), None)
        if star is None:
            raise ValueError(f"{wfs.name}: no natural guide star named {wfs.source!r}")
        if wfs.band not in star.magnitudes:
            raise ValueError(f"{wfs.name}: {star.name} has no magnitude in band {wfs.band}")
        flux = ngs_photon_rate(star.magnitudes[wfs.band], wfs.band)
    n_ph = flux * area * t_int * wfs.throughput

    fwhm0 = (
        default_spot_fwhm(cfg, wfs, zenith_angle_deg) if spot_fwhm_rad is None else spot_fwhm_rad
    )
    p = wfs.pixel_scale_arcsec * ARCSEC
    max_pix = min(wfs.pixels_per_subap, max(2, int(round(wfs.fov_arcsec / wfs.pixel_scale_arcsec))))
    nv = sampling.n_valid
    if wfs.kind == "lgs":
        k = int(wfs.source.removeprefix("LGS")) - 1
        launch = derived.launch_positions_m(cfg)[k]
        x_air = derived.airmass(cfg, zenith_angle_deg)
        eps, psi = lgs_elongation(
            sampling.centre_x,
            sampling.centre_y,
            (float(launch[0]), float(launch[1])),
            derived.lgs_range_m(cfg, zenith_angle_deg),
            cfg.lgs.sodium_thickness_m * x_air,
        )
        ex, ey = sampling.to_slope_frame(np.cos(psi), np.sin(psi))
        psi = np.arctan2(ey, ex)
    else:
        eps, psi = np.zeros(nv), np.zeros(nv)
    f_along = np.hypot(fwhm0, eps)
    f_across = np.full(nv, fwhm0)
    n_along = cog_window_pixels(f_along, p, max_pix)
    n_across = cog_window_pixels(f_across, p, max_pix)
    given = cfg.ngs_centroiding.window_pixels.get(wfs.name) if wfs.kind != "lgs" else None
    given = window_pixels if window_pixels is not None else given
    if given is not None:  # the slope computer's configured NGS window
        n_along = n_across = np.full(nv, int(given))
    elif full_window:
        n_along = n_across = np.full(nv, max_pix)
    ron = wfs.read_noise_e
    var_along = cog_photon_noise_variance(f_along, n_ph) + cog_read_noise_variance(
        ron, p, n_along, n_across, n_ph
    )
    var_across = cog_photon_noise_variance(f_across, n_ph) + cog_read_noise_variance(
        ron, p, n_across, n_along, n_ph
    )
    c, s = np.cos(psi), np.sin(psi)
    cov = np.empty((nv, 2, 2))
    cov[:, 0, 0] = c * c * var_along + s * s * var_across
    cov[:, 1, 1] = s * s * var_along + c * c * var_across
    cov[:, 0, 1] = cov[:, 1, 0] = c * s * (var_along - var_across)
    return NoiseModel(covariance=cov, n_photons=np.asarray(n_ph, dtype=float))
