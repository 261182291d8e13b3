"""Science-direction metrics of the runner: residual WFE, Maréchal Strehl, tip-tilt.

Directions (:func:`science_directions`): the seed's Table 4 projection directions
(``config.derived.projection_directions``, with their weights) and a square grid of
step ``field_step_arcsec`` over the science field (``telescope.science_fov_arcsec``
diameter: the 60″ field of the K-band requirement), duplicates merged. With the default
20″ step that is 9 field points (centre, ±20″ on the axes, (±20″, ±20″) at 28.3″) and
the 17 projection directions, 25 distinct directions in all.

Metrics (:class:`SciencePupil`), on the illuminated samples of a pupil grid (the
configuration's ``pupil_samples`` by default), for residual OPD r [m]:

* residual WFE ``σ = √(⟨r²⟩ − ⟨r⟩²)`` [m rms], piston removed, over the pupil;
* Strehl by the Maréchal approximation ``S = exp(−(2π σ/λ)²)`` at λ = 2.2 µm (K band)
  — extended Maréchal, good to a few % above S ≈ 0.1 (Roddier 1999, *Adaptive Optics
  in Astronomy*, ch. 2);
* tip-tilt: the least-squares plane ``r ≈ p + t_x x + t_y y``; ``(t_x, t_y)`` [rad] is
  the OPD gradient of that plane (same sign convention as the slopes), reported as its
  norm in mas. The WFE above includes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.optics.pupil import pixel_centres
from morfeo_calib.units import ARCSEC, MAS

#: K-band science wavelength [m].
K_BAND_M = 2.2e-6


@dataclass(frozen=True, eq=False)
class ScienceDirections:
    """Science directions: ``theta`` (n, 2) [rad], labels, field flags, projection weights."""

    theta: np.ndarray
    labels: tuple[str, ...]
    in_field: np.ndarray  # on the science-field grid
    projection_weight: np.ndarray  # Table 4 weight (normalised), 0 elsewhere

    def __len__(self) -> int:
        return len(self.theta)


def field_grid(cfg: SystemConfig, step_arcsec: float) -> np.ndarray:
    """Square grid (m, 2) [rad] of ``step_arcsec`` within the science-field radius."""
    if step_arcsec <= 0:
        raise ValueError("step_arcsec must be positive")
    radius = 0.5 * cfg.telescope.science_fov_arcsec
    k = math.floor(radius / step_arcsec + 1e-9)
    c = np.arange(-k, k + 1) * step_arcsec
    xx, yy = np.meshgrid(c, c)
    keep = np.hypot(xx, yy) <= radius + 1e-9
    return np.column_stack([xx[keep], yy[keep]]) * ARCSEC


def science_directions(cfg: SystemConfig, field_step_arcsec: float = 20.0) -> ScienceDirections:
    """Projection directions then the field grid, duplicates (within 1 mas) merged."""
    proj, w = derived.projection_directions(cfg)
    grid = field_grid(cfg, field_step_arcsec)
    theta = [tuple(t) for t in proj]
    labels = [f"P{k}" for k in range(len(proj))]
    in_field = [False] * len(proj)
    weight = list(w)
    for k, g in enumerate(grid):
        d = np.hypot(*(np.asarray(theta).reshape(-1, 2) - g).T)
        hit = np.flatnonzero(d < MAS)
        if hit.size:
            in_field[hit[0]] = True
            continue
        theta.append(tuple(g))
        labels.append(f"F{k}")
        in_field.append(True)
        weight.append(0.0)
    return ScienceDirections(
        theta=np.asarray(theta, dtype=float).reshape(-1, 2),
        labels=tuple(labels),
        in_field=np.asarray(in_field, dtype=bool),
        projection_weight=np.asarray(weight, dtype=float),
    )


def piston_removed_rms(opd: np.ndarray, axis: int = -1) -> np.ndarray:
    """RMS [m] of OPD samples along ``axis`` after removing their mean."""
    opd = np.asarray(opd, dtype=float)
    return np.sqrt(np.maximum(np.var(opd, axis=axis), 0.0))


def marechal_strehl(wfe_rms_m: np.ndarray, wavelength_m: float = K_BAND_M) -> np.ndarray:
    """Maréchal Strehl ``exp(−(2π σ/λ)²)`` of a WFE σ [m rms]."""
    s = 2.0 * math.pi * np.asarray(wfe_rms_m, dtype=float) / wavelength_m
    return np.exp(-s * s)


@dataclass(frozen=True, eq=False)
class ScienceResult:
    """Per-direction residual WFE [m rms], Strehl, tip-tilt (n, 2) [rad] and its norm [mas]."""

    wfe_m: np.ndarray
    strehl: np.ndarray
    tip_tilt_rad: np.ndarray
    tip_tilt_mas: np.ndarray
    wavelength_m: float


class SciencePupil:
    """Illuminated samples of an ``n_samples`` pupil grid and the metrics on them."""

    def __init__(self, cfg: SystemConfig, n_samples: int | None = None) -> None:
        n = cfg.telescope.pupil_samples if n_samples is None else int(n_samples)
        xs, ys = pixel_centres(n, cfg.telescope.diameter_m)
        xx, yy = np.meshgrid(xs, ys)
        lit = derived.pupil(cfg).transmission(xx, yy)
        self.n_samples = n
        self.mask = lit
        self.x = xx[lit]
        self.y = yy[lit]
        a = np.column_stack([np.ones(self.x.size), self.x, self.y])
        self._fit = np.linalg.pinv(a)[1:]  # (2, n_points): tilt rows of the plane fit

    @property
    def n_points(self) -> int:
        return self.x.size

    def evaluate(self, opd: np.ndarray, wavelength_m: float = K_BAND_M) -> ScienceResult:
        """Metrics of residual OPD (n_dir, n_points) [m] (or one (n_points,) vector)."""
        r = np.atleast_2d(np.asarray(opd, dtype=float))
        wfe = piston_removed_rms(r, axis=1)
        tt = np.einsum("dp,kp->dk", r, self._fit)
        return ScienceResult(
            wfe_m=wfe,
            strehl=marechal_strehl(wfe, wavelength_m),
            tip_tilt_rad=tt,
            tip_tilt_mas=np.hypot(tt[:, 0], tt[:, 1]) / MAS,
            wavelength_m=wavelength_m,
        )
