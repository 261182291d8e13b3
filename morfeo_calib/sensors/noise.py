"""Slope-noise covariance of the Shack-Hartmann sensors (LGS with spot elongation, NGS).

Units and ordering
    Slopes are wavefront tilts in radians (DESIGN.md); noise variances are in rad².
    Per WFS the slope vector is all x slopes then all y slopes over the valid
    subapertures in row-major order of the lenslet grid; stacked vectors concatenate
    the WFS in configuration order. The covariance of one WFS is block-sparse: a 2×2
    block per subaperture coupling its x slope (index ``i``) and y slope (``n + i``).

Centroiding noise (centre of gravity, unweighted, untruncated, per axis)
    * photon noise of a Gaussian spot of standard deviation ``σ_spot`` along the axis,
      with ``N_ph`` photo-electrons per subaperture and frame:
      ``σ²_ph = σ_spot² / N_ph``, ``σ_spot = FWHM / (2√(2 ln 2))``;
    * read noise ``σ_e`` [e⁻ RMS/pixel] over a window of ``N_w × N_w`` pixels of angular
      size ``p``: ``σ²_ron = σ_e² p² N_w² (N_w² − 1) / (12 N_ph²)`` (the exact sum
      ``Σ x_i² σ_e² / N_ph²`` over the window pixels; Rousset 1999 / Hardy 1998 form).

LGS spot elongation (Béchet et al. 2010 style)
    A subaperture at distance ``r`` from the launch telescope sees the sodium layer of
    thickness ``ΔH`` at range ``H`` (both along the line of sight) as a streak of angular
    length ``θ_el ≈ ΔH·r/H²`` pointing along the direction from the launch position to
    the subaperture. The streak is treated as the FWHM of a Gaussian sodium profile, so
    the spot is Gaussian with ``FWHM_along² = FWHM_spot² + θ_el²`` and
    ``FWHM_across = FWHM_spot``. The photon noise is ``diag(σ²_along, σ²_across)`` in the
    elongation frame, rotated into (x, y): ``C = R(α) diag(·) R(α)ᵀ``; read noise (fixed
    window) is isotropic and adds to both axes.

NGS slope noise (LO and Ref WFSs)
    The NGS slope computer is a CoG in a small window around the spot
    (``ngs_centroiding.window_pixels``, :func:`ngs_window_pixels`), not over the whole
    subaperture: photon, sky and read noise of that window's pixels only, with the pixel
    and truncation effects and the CoG gain of :mod:`morfeo_calib.sensors.windowed_cog`.
    Sky per pixel: ``ngs_photons(μ_sky, band, A, t, η) · p²`` with ``μ_sky`` the band's
    ``ngs_centroiding.sky_mag_arcsec2`` and ``p`` the pixel scale [arcsec].
    The formulas above (whole window of ``pixels_per_subap``) apply to the LGS WFSs.

NGS photometry
    Photo-electrons ``N = F₀ · 10^(−0.4 m) · A · η · t`` with the band's zero point
    ``F₀`` [photons s⁻¹ m⁻² at m = 0], collecting area ``A``, throughput ``η`` and
    integration time ``t``. ``F₀ = F_ν,0 · (Δλ/λ) / h`` from the Vega-system flux
    densities and FWHM bandwidths of Bessell (1979) (UBVRI) and Campins, Rieke &
    Lebofsky (1985) (JHK), as tabulated by J. Huchra, "Astronomical magnitude systems"
    (CfA): e.g. V: 3640 Jy, Δλ/λ = 0.16 → 8.8×10⁹ photons s⁻¹ m⁻².
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from morfeo_calib.sensors.windowed_cog import default_window_pixels, windowed_cog_noise

PLANCK = 6.62607015e-34  #: J s
JANSKY = 1e-26  #: W m⁻² Hz⁻¹
FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))

#: band → (central wavelength [m], Δλ/λ (FWHM), flux density at m = 0 [Jy]).
PHOTOMETRIC_BANDS: dict[str, tuple[float, float, float]] = {
    "U": (0.36e-6, 0.15, 1810.0),
    "B": (0.44e-6, 0.22, 4260.0),
    "V": (0.55e-6, 0.16, 3640.0),
    "R": (0.64e-6, 0.23, 3080.0),
    "I": (0.79e-6, 0.19, 2550.0),
    "J": (1.26e-6, 0.16, 1600.0),
    "H": (1.60e-6, 0.23, 1080.0),
    "K": (2.22e-6, 0.23, 670.0),
}


def zero_point_photons(band: str) -> float:
    """Photon flux of a magnitude-0 star in ``band`` [photons s⁻¹ m⁻²]."""
    if band not in PHOTOMETRIC_BANDS:
        raise ValueError(f"no photometric zero point for band {band!r}")
    _, dl_l, f0 = PHOTOMETRIC_BANDS[band]
    return f0 * JANSKY * dl_l / PLANCK


def ngs_photons(
    magnitude: float, band: str, area_m2: float, integration_time_s: float, throughput: float
) -> float:
    """Photo-electrons collected on ``area_m2`` in one integration (see module docstring)."""
    return (
        zero_point_photons(band)
        * 10.0 ** (-0.4 * magnitude)
        * area_m2
        * throughput
        * integration_time_s
    )


def cog_noise_variance(
    n_photons, spot_fwhm_rad, pixel_scale_rad: float, window_pixels: int, read_noise_e: float
) -> tuple[np.ndarray, np.ndarray]:
    """Photon and read-noise CoG variances per axis [rad²] (module docstring formulas)."""
    n = np.asarray(n_photons, dtype=float)
    if np.any(n <= 0):
        raise ValueError("photon counts must be positive")
    sig = np.asarray(spot_fwhm_rad, dtype=float) * FWHM_TO_SIGMA
    photon = sig**2 / n
    nw2 = float(window_pixels) ** 2
    read = read_noise_e**2 * pixel_scale_rad**2 * nw2 * (nw2 - 1.0) / (12.0 * n**2)
    return photon, read


def elongation(
    centres_m: np.ndarray,
    launch_m: Sequence[float] | np.ndarray,
    range_m: float,
    thickness_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Elongation length ``ΔH·r/H²`` [rad] and direction angle [rad] per subaperture.

    ``centres_m`` (n, 2) and ``launch_m`` (2,) are (x, y) positions in the pupil plane, in
    the frame of the slopes; the angle is measured from +x towards +y.
    """
    d = np.asarray(centres_m, dtype=float) - np.asarray(launch_m, dtype=float)[None, :]
    r = np.hypot(d[:, 0], d[:, 1])
    return thickness_m * r / range_m**2, np.arctan2(d[:, 1], d[:, 0])


@dataclass(frozen=True)
class SlopeNoise:
    """Noise covariance of one WFS: per-subaperture 2×2 blocks [rad²].

    ``xx[i]``, ``yy[i]``, ``xy[i]`` are the variances of slopes ``i`` (x) and ``n + i`` (y)
    and their covariance. Every block must be positive definite.
    """

    xx: np.ndarray
    yy: np.ndarray
    xy: np.ndarray

    def __post_init__(self):
        for name in ("xx", "yy", "xy"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))
        if not (self.xx.shape == self.yy.shape == self.xy.shape and self.xx.ndim == 1):
            raise ValueError("xx, yy, xy must be 1-D arrays of equal length")
        if np.any(self.xx <= 0) or np.any(self.xx * self.yy - self.xy**2 <= 0):
            raise ValueError("a 2x2 noise block is not positive definite")

    @property
    def n_subap(self) -> int:
        return self.xx.size

    @property
    def n_slopes(self) -> int:
        return 2 * self.xx.size

    def blocks(self) -> np.ndarray:
        """The blocks as an (n, 2, 2) array."""
        return np.stack([np.stack([self.xx, self.xy], -1), np.stack([self.xy, self.yy], -1)], 1)

    def inverse(self) -> SlopeNoise:
        """The block inverse (as a :class:`SlopeNoise` holding Cn⁻¹ blocks)."""
        det = self.xx * self.yy - self.xy**2
        return SlopeNoise(self.yy / det, self.xx / det, -self.xy / det)

    def to_sparse(self) -> sp.csr_matrix:
        """The (2n, 2n) matrix in x-all-then-y-all ordering (three diagonals)."""
        n = self.n_subap
        return sp.diags(
            [self.xy, np.concatenate([self.xx, self.yy]), self.xy], [-n, 0, n], format="csr"
        )

    def whitening(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lower-triangular ``W`` per block with ``Wᵀ W = C⁻¹`` (``W = chol(C)⁻¹``).

        Returns ``(w11, w21, w22)``: ``x' = w11·x``, ``y' = w21·x + w22·y``.
        """
        l11 = np.sqrt(self.xx)
        l21 = self.xy / l11
        l22 = np.sqrt(self.yy - l21**2)
        return 1.0 / l11, -l21 / (l11 * l22), 1.0 / l22


class StackedNoise:
    """Noise covariance of stacked WFS slope vectors (block diagonal over the WFS)."""

    def __init__(self, parts: Sequence[SlopeNoise]):
        self.parts = tuple(parts)
        self.offsets = np.cumsum([0] + [p.n_slopes for p in self.parts])

    @property
    def n_slopes(self) -> int:
        return int(self.offsets[-1])

    def to_sparse(self) -> sp.csr_matrix:
        return sp.block_diag([p.to_sparse() for p in self.parts], format="csr")

    def inverse_sparse(self) -> sp.csr_matrix:
        return sp.block_diag([p.inverse().to_sparse() for p in self.parts], format="csr")

    def _segments(self):
        for p, o in zip(self.parts, self.offsets[:-1], strict=True):
            n = p.n_subap
            yield p, slice(o, o + n), slice(o + n, o + 2 * n)

    def whiten_rows_(self, a: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """``a ← W a`` in place (rows are slopes), ``Wᵀ W = Cn⁻¹``; returns ``a``."""
        if a.shape[0] != self.n_slopes:
            raise ValueError(f"{a.shape[0]} rows, noise has {self.n_slopes} slopes")
        for p, xs, ys in self._segments():
            w11, w21, w22 = (w.astype(a.dtype) for w in p.whitening())
            shape = (-1,) + (1,) * (a.ndim - 1)
            for c in range(0, a.shape[1] if a.ndim > 1 else 1, chunk):
                cs = (slice(None), slice(c, c + chunk)) if a.ndim > 1 else (slice(None),)
                x, y = a[xs][cs], a[ys][cs]
                y *= w22.reshape(shape)
                y += w21.reshape(shape) * x
                x *= w11.reshape(shape)
        return a

    def whiten_cols_(self, a: np.ndarray) -> np.ndarray:
        """``a ← a W`` in place (columns are slopes); returns ``a``."""
        if a.shape[1] != self.n_slopes:
            raise ValueError(f"{a.shape[1]} columns, noise has {self.n_slopes} slopes")
        for p, xs, ys in self._segments():
            w11, w21, w22 = (w.astype(a.dtype) for w in p.whitening())
            x, y = a[:, xs], a[:, ys]
            x *= w11
            x += y * w21
            y *= w22
        return a

    def apply_inverse(self, a: np.ndarray) -> np.ndarray:
        """``Cn⁻¹ a`` (rows are slopes) as a new array."""
        out = np.empty_like(a)
        for p, xs, ys in self._segments():
            q = p.inverse()
            shape = (-1,) + (1,) * (a.ndim - 1)
            out[xs] = q.xx.reshape(shape) * a[xs] + q.xy.reshape(shape) * a[ys]
            out[ys] = q.xy.reshape(shape) * a[xs] + q.yy.reshape(shape) * a[ys]
        return out


def lgs_slope_noise(
    centres_m: np.ndarray,
    launch_m: Sequence[float] | np.ndarray,
    range_m: float,
    thickness_m: float,
    n_photons,
    spot_fwhm_rad: float,
    pixel_scale_rad: float,
    window_pixels: int,
    read_noise_e: float,
) -> SlopeNoise:
    """LGS noise with elongation; geometry in the slopes' (x, y) frame (module docstring)."""
    length, angle = elongation(centres_m, launch_m, range_m, thickness_m)
    along = np.sqrt(spot_fwhm_rad**2 + length**2)
    ph_along, read = cog_noise_variance(
        n_photons, along, pixel_scale_rad, window_pixels, read_noise_e
    )
    ph_across, _ = cog_noise_variance(
        n_photons, spot_fwhm_rad, pixel_scale_rad, window_pixels, read_noise_e
    )
    ph_across = np.broadcast_to(ph_across, ph_along.shape)
    c, s = np.cos(angle), np.sin(angle)
    xx = c**2 * ph_along + s**2 * ph_across + read
    yy = s**2 * ph_along + c**2 * ph_across + read
    xy = c * s * (ph_along - ph_across)
    return SlopeNoise(xx, yy, np.broadcast_to(xy, xx.shape))


def ngs_slope_noise(
    n_subap: int,
    n_photons,
    spot_fwhm_rad: float,
    pixel_scale_rad: float,
    window_pixels: int,
    read_noise_e: float,
) -> SlopeNoise:
    """Diagonal NGS noise: same isotropic CoG variance on x and y of every subaperture."""
    ph, read = cog_noise_variance(
        n_photons, spot_fwhm_rad, pixel_scale_rad, window_pixels, read_noise_e
    )
    var = np.broadcast_to(ph + read, (n_subap,)).astype(float)
    return SlopeNoise(var, var.copy(), np.zeros(n_subap))


# ------------------------------------------------------------------ from a configuration


def default_spot_fwhm_rad(cfg, wfs, zenith_angle_deg: float | None = None) -> float:
    """Spot FWHM [rad] assumed when none is given.

    ``lgs`` and ``ref``: seeing-limited, ``√((0.98 λ/r0(λ))² + (λ/d)²)`` with ``r0(λ)`` the
    line-of-sight Fried parameter scaled as ``λ^(6/5)`` and ``d`` the subaperture size;
    ``lo`` (behind the high-order correction): diffraction-limited ``λ/d``.
    """
    from morfeo_calib.config import derived
    from morfeo_calib.units import NM

    lam = wfs.wavelength_nm * NM
    d = cfg.telescope.diameter_m / wfs.n_subap
    if wfs.kind == "lo":
        return lam / d
    lam_ref = cfg.atmosphere.reference_wavelength_nm * NM
    r0 = derived.r0_los_m(cfg, zenith_angle_deg) * (lam / lam_ref) ** 1.2
    return math.hypot(0.98 * lam / r0, lam / d)


def wfs_slope_noise(
    cfg, wfs, zenith_angle_deg: float | None = None, spot_fwhm_rad: float | None = None
) -> SlopeNoise:
    """Noise covariance of one configured WFS over its valid subapertures.

    Slopes are measured along the lenslet axes (docs/conventions.md), so the geometry is
    expressed in the lenslet frame: subaperture centres in that frame, and the launch
    position rotated into it (by −lenslet_rotation). LGS: photons from ``lgs.photons_per_m2_per_s``
    × subaperture area × illuminated fraction × throughput / frame rate; launch position
    from :func:`~morfeo_calib.config.derived.launch_positions_m`; sodium range and
    thickness along the line of sight (both × airmass). NGS: magnitude of the source in
    the WFS band, integration time 1/frame rate; a single-lenslet sensor collects the
    whole annular pupil.
    """
    from morfeo_calib.config import derived
    from morfeo_calib.sensors.lenslets import illuminated_fraction
    from morfeo_calib.units import ARCSEC

    grid = derived.lenslet_grid(cfg, wfs)
    valid = derived.valid_subaperture_map(cfg, wfs)
    xx, yy = grid.centres_local()
    if not grid.pupil_image.is_identity:
        # the pupil points the lenslets look at, on axes parallel to the lenslets
        px, py = grid.to_pupil(xx, yy)
        cr, sr = math.cos(grid.rotation), math.sin(grid.rotation)
        xx, yy = cr * px + sr * py, -sr * px + cr * py
    centres = np.column_stack([xx[valid], yy[valid]])
    frac = illuminated_fraction(grid, derived.pupil(cfg))[valid]
    if not grid.pupil_image.is_identity:  # pupil area imaged on a lenslet: frac·d²/det S
        frac = frac / float(np.linalg.det(grid.pupil_image.stretch()))
    t_int = 1.0 / wfs.frame_rate_hz
    fwhm = spot_fwhm_rad or default_spot_fwhm_rad(cfg, wfs, zenith_angle_deg)
    pix = wfs.pixel_scale_arcsec * ARCSEC
    if wfs.kind == "lgs":
        k = int(wfs.source.removeprefix("LGS")) - 1
        lx, ly = derived.launch_positions_m(cfg)[k]
        c, sn = math.cos(grid.rotation), math.sin(grid.rotation)
        launch = np.array([c * lx + sn * ly, -sn * lx + c * ly])  # pupil → lenslet frame
        x = derived.airmass(cfg, zenith_angle_deg)
        n_ph = cfg.lgs.photons_per_m2_per_s * grid.pitch**2 * frac * wfs.throughput * t_int
        return lgs_slope_noise(
            centres,
            launch,
            derived.lgs_range_m(cfg, zenith_angle_deg),
            cfg.lgs.sodium_thickness_m * x,
            n_ph,
            fwhm,
            pix,
            wfs.pixels_per_subap,
            wfs.read_noise_e,
        )
    star = next(s for s in cfg.ngs if s.name == wfs.source)
    if wfs.band not in star.magnitudes:
        raise ValueError(f"{star.name} has no magnitude in band {wfs.band} for {wfs.name}")
    if wfs.n_subap == 1:
        t = cfg.telescope
        area = np.array([math.pi / 4 * t.diameter_m**2 * (1 - t.obstruction_ratio**2)])
    else:
        area = grid.pitch**2 * frac
    n_ph = ngs_photons(star.magnitudes[wfs.band], wfs.band, 1.0, t_int, wfs.throughput) * area
    # sky photo-electrons per pixel: surface brightness × pixel solid angle [arcsec²]
    sky_mag = cfg.ngs_centroiding.sky_mag_arcsec2[wfs.band]
    sky = ngs_photons(sky_mag, wfs.band, 1.0, t_int, wfs.throughput) * wfs.pixel_scale_arcsec**2
    n_win = ngs_window_pixels(cfg, wfs, fwhm)
    var = np.array(
        [
            windowed_cog_noise(
                float(n), fwhm, pix, n_win, wfs.read_noise_e, float(sky * a)
            ).variance
            for n, a in zip(n_ph, area, strict=True)
        ]
    )
    return SlopeNoise(var, var.copy(), np.zeros_like(var))


def ngs_window_pixels(cfg, wfs, spot_fwhm_rad: float | None = None) -> int:
    """Side [pixels] of the CoG window of NGS WFS ``wfs``: ``ngs_centroiding.window_pixels``
    or :func:`~morfeo_calib.sensors.windowed_cog.default_window_pixels` of the spot FWHM
    (:func:`default_spot_fwhm_rad` unless given), at most the subaperture's pixels and
    field stop."""
    from morfeo_calib.units import ARCSEC

    given = cfg.ngs_centroiding.window_pixels.get(wfs.name)
    if given is not None:
        return int(given)
    fwhm = spot_fwhm_rad or default_spot_fwhm_rad(cfg, wfs)
    most = min(wfs.pixels_per_subap, max(2, int(round(wfs.fov_arcsec / wfs.pixel_scale_arcsec))))
    return default_window_pixels(fwhm, wfs.pixel_scale_arcsec * ARCSEC, most)


def noise_covariance(
    cfg, kind: str | None = "lgs", zenith_angle_deg: float | None = None
) -> StackedNoise:
    """Stacked noise of the configured WFS of one ``kind`` (``None``: all), config order."""
    return StackedNoise(
        [wfs_slope_noise(cfg, w, zenith_angle_deg) for w in cfg.wfs if kind in (None, w.kind)]
    )
