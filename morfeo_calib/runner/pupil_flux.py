"""The runner's subaperture flux maps: the light each lenslet of a WFS collects.

Independent of ``sensors/`` and ``pupil/``: the true pupil image is the runner's own
(:class:`~morfeo_calib.runner.sh_model.TruePupilImage`, the gate's
``validation.true_wfs_pupil`` by default). Every lenslet (all ``n × n``, lit or not) is
point-sampled on ``samples × samples`` points of its square in the lenslet frame, each
mapped to the pupil by the true image and lit where the pupil transmits (annulus and
spider vanes). The pupil area imaged on lenslet ``k`` is ``frac_k · d² / det S`` (the
image of a pupil area is ``det S`` times larger), so its photo-electrons per frame are

    ``N_k = Φ · frac_k · d² / det S · τ / f``

with ``Φ`` the photon flux at the telescope [ph s⁻¹ m⁻²] (LGS: ``lgs.photons_per_m2_per_s``;
NGS from its magnitude, :func:`~morfeo_calib.runner.sh_noise.ngs_photon_rate`), ``τ`` the
throughput and ``f`` the frame rate. A map averages ``frames`` frames; its noise per frame
is photon noise plus the read noise of the lenslet's ``pixels_per_subap²`` pixels,
``σ² = N + n_pix · RON²`` (Gaussian approximation of the Poisson counts), ``σ/√frames``
after averaging.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig, WavefrontSensor
from morfeo_calib.runner.sh_model import TruePupilImage, true_pupil_image
from morfeo_calib.runner.sh_noise import ngs_photon_rate
from morfeo_calib.units import DEG


def lit_fraction(
    cfg: SystemConfig, wfs: WavefrontSensor, image: TruePupilImage, samples: int = 64
) -> np.ndarray:
    """Fraction (n, n) of each lenslet's area on which the true pupil image falls."""
    n = wfs.n_subap
    d = cfg.telescope.diameter_m / n
    c = (np.arange(n) - 0.5 * (n - 1)) * d
    off = ((np.arange(samples) + 0.5) / samples - 0.5) * d
    pup = derived.pupil(cfg)
    rot = wfs.lenslet_rotation_deg * DEG
    out = np.empty((n, n))
    for i in range(n):  # one row of lenslets at a time (memory: n·samples² points)
        u = c[None, :, None] + off[None, None, :]  # [sub-row, lenslet, sub-column]
        v = c[i] + off[:, None, None]
        u, v = np.broadcast_arrays(u, v)
        x, y = image.lenslet_to_pupil(u, v, rot, d)
        out[i] = pup.transmission(x, y).mean(axis=(0, 2))
    return out


def photon_rate(cfg: SystemConfig, wfs: WavefrontSensor) -> float:
    """Photon flux at the telescope [ph s⁻¹ m⁻²] of the guide star ``wfs`` looks at."""
    if wfs.kind == "lgs":
        return cfg.lgs.photons_per_m2_per_s
    star = next((s for s in cfg.ngs if s.name == wfs.source), None)
    if star is None or wfs.band not in star.magnitudes:
        raise ValueError(f"{wfs.name}: no magnitude of {wfs.source!r} in band {wfs.band}")
    return ngs_photon_rate(star.magnitudes[wfs.band], wfs.band)


def flux_map(
    cfg: SystemConfig,
    wfs_name: str,
    *,
    image: TruePupilImage | None = None,
    frames: int = 100,
    rng: np.random.Generator | None = None,
    samples: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean flux (n, n) [e⁻ per frame] over ``frames`` frames and its 1σ (module docstring);
    noise-free when ``rng`` is None (the 1σ is still the noise of such a map)."""
    sensors = {w.name: w for w in cfg.wfs}
    if wfs_name not in sensors:
        raise KeyError(f"no WFS named {wfs_name!r}; known: {sorted(sensors)}")
    if frames < 1:
        raise ValueError(f"frames must be ≥ 1, got {frames}")
    w = sensors[wfs_name]
    img = true_pupil_image(cfg, w, image)
    d = cfg.telescope.diameter_m / w.n_subap
    g = 1.0 + img.magnification
    det = (g + img.anamorphosis_0) * (g - img.anamorphosis_0) - img.anamorphosis_45**2
    frac = lit_fraction(cfg, w, img, samples)
    n_e = photon_rate(cfg, w) * frac * d * d / det * w.throughput / w.frame_rate_hz
    std = np.sqrt(n_e + w.pixels_per_subap**2 * w.read_noise_e**2) / math.sqrt(frames)
    if rng is None:
        return n_e, std
    return n_e + std * rng.standard_normal(n_e.shape), std
