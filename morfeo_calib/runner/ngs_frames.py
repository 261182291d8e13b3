"""The runner's NGS WFS pixel frames at the acquisition integration time (its own optics).

A Shack-Hartmann NGS WFS of ``n × n`` square subapertures of side ``d = D/n`` sees the
star through seeing: each subaperture's spot is the long-exposure PSF of its aperture
through Kolmogorov turbulence, from the optical transfer function

    OTF(f) = Λ(λf_x/d) Λ(λf_y/d) · exp(−3.44 (λ|f| / r₀)^{5/3}),   Λ(u) = max(1 − |u|, 0)

(Fried 1966; ``f`` in cycles per radian, ``r₀`` at the sensing wavelength), computed on an
oversampled angular grid and binned to the detector's pixels, shifted to the star's
position plus a per-subaperture offset (the differential low-order aberrations, Gaussian
of RMS ``subaperture_jitter_arcsec`` per axis), and cut by the subaperture's pixel window.
A subaperture receives the star's photons in proportion to its illuminated area (an
annular pupil of central obstruction ``obstruction``); it is valid when that fraction
reaches ``illumination_threshold``. Every pixel adds the sky (``sky_mag_arcsec2`` in the
WFS band), photon noise is Poisson on star + sky, read noise Gaussian (``read_noise_e``).

:meth:`NGSFrameModel.coadded` draws the sum of the valid subapertures' frames directly:
a sum of independent Poisson counts is Poisson with the summed mean and the read noise
adds in quadrature, so it is the same random image as summing
:meth:`NGSFrameModel.subaperture_frames` (a test checks both moments), at the cost of one
FFT. Units: angles [arcsec] at the interface, pixels counted from the frame's centre
(pixel ``(n−1)/2`` is 0), electrons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.sensors.noise import ngs_photons
from morfeo_calib.units import ARCSEC

#: Oversampling of the detector pixels on the PSF grid.
OVERSAMPLING = 3
#: Side of the PSF grid in detector pixels (≥ 2× the window: no wrap-around).
GRID_PIXELS = 96


@dataclass(frozen=True)
class NGSFrameModel:
    """The optics and detector of one NGS WFS and the conditions of an acquisition."""

    telescope_diameter_m: float
    obstruction: float
    n_subap: int
    pixels_per_subap: int
    pixel_scale_arcsec: float
    wavelength_nm: float
    band: str
    throughput: float
    read_noise_e: float
    illumination_threshold: float
    integration_time_s: float
    seeing_arcsec: float  # line of sight, at 500 nm
    sky_mag_arcsec2: float
    subaperture_jitter_arcsec: float = 0.05
    #: side of the PSF grid in detector pixels (≥ 2× the window: no wrap-around)
    grid_pixels: int = GRID_PIXELS
    _otf: np.ndarray = field(init=False, repr=False, compare=False)
    _fx: np.ndarray = field(init=False, repr=False, compare=False)
    _weights: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.seeing_arcsec <= 0 or self.integration_time_s <= 0:
            raise ValueError("seeing and integration time must be positive")
        if self.grid_pixels < 2 * self.pixels_per_subap:
            raise ValueError(
                f"grid_pixels {self.grid_pixels} < 2 × the window {self.pixels_per_subap}"
            )
        n = self.grid_pixels * OVERSAMPLING
        dtheta = self.pixel_scale_arcsec * ARCSEC / OVERSAMPLING
        f = np.fft.fftfreq(n, d=dtheta)  # cycles per radian
        fx, fy = np.meshgrid(f, f, indexing="xy")
        lam = self.wavelength_nm * 1e-9
        d = self.telescope_diameter_m / self.n_subap
        r0 = self.r0_m
        tri = np.clip(1 - np.abs(lam * fx / d), 0, None) * np.clip(
            1 - np.abs(lam * fy / d), 0, None
        )
        otf = tri * np.exp(-3.44 * (lam * np.hypot(fx, fy) / r0) ** (5.0 / 3.0))
        object.__setattr__(self, "_otf", otf / otf[0, 0])
        object.__setattr__(self, "_fx", (fx, fy))
        object.__setattr__(self, "_weights", self._illumination())

    # ------------------------------------------------------------------ geometry
    @property
    def r0_m(self) -> float:
        """Fried parameter at the sensing wavelength [m] (``r₀ ∝ λ^{6/5}``)."""
        r0_500 = 0.98 * 500e-9 / (self.seeing_arcsec * ARCSEC)
        return r0_500 * (self.wavelength_nm / 500.0) ** 1.2

    def _illumination(self) -> np.ndarray:
        """Illuminated fraction of each subaperture (row-major ``n × n``)."""
        n, m = self.n_subap, 32
        u = (np.arange(n * m) + 0.5) / (n * m) * 2 - 1  # [-1, 1] across the pupil
        x, y = np.meshgrid(u, u)
        r = np.hypot(x, y)
        lit = (r <= 1.0) & (r >= self.obstruction)
        return lit.reshape(n, m, n, m).mean(axis=(1, 3)).ravel()

    @property
    def seeing_fwhm_px(self) -> float:
        """Expected spot FWHM [pixels]: the seeing's ``0.98 λ / r₀`` at the sensing
        wavelength (the subaperture's diffraction is negligible beside it)."""
        return 0.98 * self.wavelength_nm * 1e-9 / self.r0_m / ARCSEC / self.pixel_scale_arcsec

    @property
    def coadded_read_noise_e(self) -> float:
        """Read noise of a pixel of the co-added frame [e⁻ RMS]: ``√n_valid · σ_e``."""
        return math.sqrt(int(self.valid.sum())) * self.read_noise_e

    @property
    def valid(self) -> np.ndarray:
        return self._weights >= self.illumination_threshold

    def star_electrons(self, r_mag: float) -> float:
        """Star photo-electrons over the whole pupil in one integration."""
        d = self.telescope_diameter_m / self.n_subap
        area = float(np.sum(self._weights[self.valid])) * d * d
        return ngs_photons(r_mag, self.band, area, self.integration_time_s, self.throughput)

    def sky_electrons_per_pixel(self) -> float:
        """Sky photo-electrons per pixel of one subaperture in one integration."""
        from morfeo_calib.sensors.noise import zero_point_photons

        d = self.telescope_diameter_m / self.n_subap
        flux = zero_point_photons(self.band) * 10.0 ** (-0.4 * self.sky_mag_arcsec2)
        return flux * self.pixel_scale_arcsec**2 * d * d * self.throughput * self.integration_time_s

    # ------------------------------------------------------------------ images
    def _image(self, shifts_arcsec: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Σ_k w_k · PSF shifted by ``shifts_arcsec[k]`` [arcsec], binned to pixels and
        cut to the subaperture window (its total over the whole plane is Σ w_k)."""
        fx, fy = self._fx
        n, o, p = self.grid_pixels, OVERSAMPLING, self.pixels_per_subap
        lo = (n - p) // 2
        # angle of the window's centre on the fine grid (fine sample n·o/2 is angle 0):
        # shift by it so that a star at 0 sits at the window's centre (p − 1)/2
        centre = (o * (lo + (p - 1) / 2) + (o - 1) / 2 - n * o / 2) * self.pixel_scale_arcsec / o
        sx = (shifts_arcsec[:, 0] + centre) * ARCSEC
        sy = (shifts_arcsec[:, 1] + centre) * ARCSEC
        f = fx[0]  # the grid's frequencies (fx varies along columns, fy along rows)
        ay = np.exp(-2j * math.pi * np.outer(f, sy))  # [n·o, K]
        ax = np.exp(-2j * math.pi * np.outer(f, sx))
        phase = (ay * np.asarray(weights, float)) @ ax.T  # Σ_k w_k e^{−2πi(f_y b_k + f_x a_k)}
        fine = np.real(np.fft.fftshift(np.fft.ifft2(self._otf * phase)))
        binned = fine.reshape(n, o, n, o).sum(axis=(1, 3))
        return binned[lo : lo + p, lo : lo + p]

    def _offsets(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.normal(0.0, self.subaperture_jitter_arcsec, size=(n, 2))

    def coadded(self, star_arcsec, r_mag: float, rng: np.random.Generator) -> np.ndarray:
        """The sum of the valid subapertures' frames of one integration [e⁻]."""
        w = self._weights[self.valid]
        shifts = np.asarray(star_arcsec, float)[None, :] + self._offsets(rng, w.size)
        mean = self.star_electrons(r_mag) / w.sum() * self._image(shifts, w)
        mean = np.maximum(mean, 0.0) + w.size * self.sky_electrons_per_pixel()
        read = math.sqrt(w.size) * self.read_noise_e
        return rng.poisson(mean).astype(float) + rng.normal(0.0, read, size=mean.shape)

    def subaperture_frames(self, star_arcsec, r_mag: float, rng: np.random.Generator):
        """Every valid subaperture's frame of one integration, ``[n_valid, p, p]`` [e⁻]."""
        w = self._weights[self.valid]
        shifts = np.asarray(star_arcsec, float)[None, :] + self._offsets(rng, w.size)
        per_weight = self.star_electrons(r_mag) / w.sum()
        out = []
        for k in range(w.size):
            mean = per_weight * self._image(shifts[k : k + 1], w[k : k + 1])
            mean = np.maximum(mean, 0.0) + self.sky_electrons_per_pixel()
            frame = rng.poisson(mean) + rng.normal(0.0, self.read_noise_e, size=mean.shape)
            out.append(frame)
        return np.asarray(out, float)

    def expected_coadded(self, star_arcsec, r_mag: float, rng: np.random.Generator):
        """The noise-free mean of :meth:`coadded` (same offsets drawn from ``rng``)."""
        w = self._weights[self.valid]
        shifts = np.asarray(star_arcsec, float)[None, :] + self._offsets(rng, w.size)
        mean = self.star_electrons(r_mag) / w.sum() * self._image(shifts, w)
        return np.maximum(mean, 0.0) + w.size * self.sky_electrons_per_pixel()


def frame_model(cfg, wfs_name: str, *, seeing_arcsec: float, sky_mag_arcsec2: float,
                integration_time_s: float = 1.0, **kwargs) -> NGSFrameModel:  # fmt: skip
    """The :class:`NGSFrameModel` of a configured NGS WFS."""
    w = next((w for w in cfg.wfs if w.name == wfs_name), None)
    if w is None or w.kind == "lgs":
        names = [w.name for w in cfg.wfs if w.kind != "lgs"]
        raise ValueError(f"no NGS WFS named {wfs_name!r}; the configuration has {names}")
    return NGSFrameModel(
        telescope_diameter_m=cfg.telescope.diameter_m,
        obstruction=cfg.telescope.obstruction_ratio,
        n_subap=w.n_subap,
        pixels_per_subap=w.pixels_per_subap,
        pixel_scale_arcsec=w.pixel_scale_arcsec,
        wavelength_nm=w.wavelength_nm,
        band=w.band,
        throughput=w.throughput,
        read_noise_e=w.read_noise_e,
        illumination_threshold=w.illumination_threshold,
        integration_time_s=integration_time_s,
        seeing_arcsec=seeing_arcsec,
        sky_mag_arcsec2=sky_mag_arcsec2,
        **kwargs,
    )
