"""NGS slope noise of the windowed CoG against pixel-level simulated spots (issue 31).

Independent truth: photons are drawn one by one (Poisson count, Gaussian arrival
positions), binned into the detector pixels of the configured window, sky photons
(Poisson) and read noise (Gaussian) are added, the mean sky is subtracted, and the CoG
is computed in the window, many frames over. Its variance, divided by the square of the
CoG gain measured on noiseless spots rendered by fine numerical integration (shifted by
±0.05 pixel), is the calibrated slope noise that
:func:`morfeo_calib.sensors.noise.wfs_slope_noise` must predict (within 10 %).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.pipeline.build import elevation_nodes, plan
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.sensors.lenslets import illuminated_fraction
from morfeo_calib.sensors.noise import (
    default_spot_fwhm_rad,
    ngs_photons,
    ngs_window_pixels,
    wfs_slope_noise,
)
from morfeo_calib.sensors.windowed_cog import MIN_FLUX_SNR, windowed_cog_noise
from morfeo_calib.units import ARCSEC

FRAMES = 20000
SIG_FROM_FWHM = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


def _pixel_cogs(rng, n_photons, sigma_px, n, sky_e, ron_e, frames, chunk=2000):
    """Raw CoG x [pixels] of ``frames`` simulated frames (window n×n, spot at its centre)."""
    out = []
    u = np.arange(n) - (n - 1) / 2.0
    for start in range(0, frames, chunk):
        m = min(chunk, frames - start)
        counts = rng.poisson(n_photons, m)
        tot = int(counts.sum())
        frame_of = np.repeat(np.arange(m), counts)
        ix = np.floor(rng.normal(0.0, sigma_px, tot) + n / 2.0).astype(np.int64)
        iy = np.floor(rng.normal(0.0, sigma_px, tot) + n / 2.0).astype(np.int64)
        inside = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
        flat = (frame_of * n * n + iy * n + ix)[inside]
        img = np.bincount(flat, minlength=m * n * n).reshape(m, n, n).astype(float)
        img += rng.poisson(sky_e, img.shape) - sky_e
        img += rng.normal(0.0, ron_e, img.shape)
        out.append((img.sum(axis=1) @ u) / img.sum(axis=(1, 2)))
    return np.concatenate(out)


def _cog_gain(sigma_px, n, shift=0.05, oversample=400):
    """d CoG / d shift of a noiseless pixelated Gaussian (midpoint-rule rendering)."""
    edges = np.linspace(-n / 2.0, n / 2.0, n * oversample + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    u = np.arange(n) - (n - 1) / 2.0

    def cog(d):
        prof = np.exp(-0.5 * ((mid - d) / sigma_px) ** 2).reshape(n, oversample).sum(axis=1)
        return float(prof @ u / prof.sum())  # separable: the y profile cancels

    return (cog(shift) - cog(-shift)) / (2 * shift)


def _with_magnitude(cfg, wfs, mag, rate_hz=None):
    stars = tuple(
        s.model_copy(update={"magnitudes": {**s.magnitudes, wfs.band: mag}})
        if s.name == wfs.source
        else s
        for s in cfg.ngs
    )
    w = wfs if rate_hz is None else wfs.model_copy(update={"frame_rate_hz": rate_hz})
    c = cfg.model_copy(
        update={"ngs": stars, "wfs": tuple(w if v.name == w.name else v for v in cfg.wfs)}
    )
    return c, w


def _best_lit(cfg, w):
    """(index among the valid subapertures, collecting area [m²]) of the most lit one."""
    t = cfg.telescope
    if w.n_subap == 1:
        return 0, math.pi / 4 * t.diameter_m**2 * (1 - t.obstruction_ratio**2)
    grid = derived.lenslet_grid(cfg, w)
    frac = illuminated_fraction(grid, derived.pupil(cfg))[derived.valid_subaperture_map(cfg, w)]
    k = int(np.argmax(frac))
    return k, grid.pitch**2 * float(frac[k])


def _simulated_variance(cfg, w, seed):
    """(calibrated CoG variance [rad²] of the most lit subaperture, its index)."""
    k, area = _best_lit(cfg, w)
    star = next(s for s in cfg.ngs if s.name == w.source)
    t_int = 1.0 / w.frame_rate_hz
    n_ph = ngs_photons(star.magnitudes[w.band], w.band, area, t_int, w.throughput)
    sky_mag = cfg.ngs_centroiding.sky_mag_arcsec2[w.band]
    sky = ngs_photons(sky_mag, w.band, area, t_int, w.throughput) * w.pixel_scale_arcsec**2
    p = w.pixel_scale_arcsec * ARCSEC
    sig_px = default_spot_fwhm_rad(cfg, w) * SIG_FROM_FWHM / p
    n = ngs_window_pixels(cfg, w)
    cogs = _pixel_cogs(np.random.default_rng(seed), n_ph, sig_px, n, sky, w.read_noise_e, FRAMES)
    return np.var(cogs) * p**2 / _cog_gain(sig_px, n) ** 2, k


def _sweep(values, quick):
    """Parameters: those in ``quick`` in the default run (slow), the rest of the sweep
    behind ``make test-heavy``."""
    mark = {True: pytest.mark.slow, False: pytest.mark.heavy}
    return [pytest.param(v, marks=mark[v in quick]) for v in values]


@pytest.mark.parametrize("mag", _sweep([14.0, 15.0, 16.0, 17.0, 18.0, 19.0, 20.0], (16.0, 20.0)))
def test_lo_full_aperture_noise_matches_pixel_spots(morfeo_cfg, mag):
    w0 = next(w for w in morfeo_cfg.wfs if w.name == "LOWFS1")
    cfg, w = _with_magnitude(morfeo_cfg, w0, mag)
    measured, _ = _simulated_variance(cfg, w, seed=int(mag * 10))
    model = wfs_slope_noise(cfg, w)
    assert model.xx[0] == pytest.approx(measured, rel=0.10)
    assert model.yy[0] == model.xx[0]


#: Seed Table 2 (2×2 config., H) and Table 3 (Ref, R): integration time [s] per magnitude.
TABLE2_2X2 = {14.0: 1e-3, 15.0: 2e-3, 16.0: 2e-3, 17.0: 4e-3, 18.0: 4e-3, 19.0: 6e-3, 20.0: 8e-3}
TABLE3 = {17.0: 10e-3, 18.0: 12e-3, 19.0: 24e-3, 20.0: 50e-3, 21.0: 72e-3}


@pytest.mark.parametrize("mag", _sweep(sorted(TABLE2_2X2), (17.0,)))
def test_lo_2x2_noise_matches_pixel_spots(morfeo_cfg, mag):
    """The 2×2 LO WFS (a quarter pupil per lenslet) at the seed's integration times."""
    w0 = next(w for w in morfeo_cfg.wfs if w.name == "LOWFS3")
    cfg, w = _with_magnitude(morfeo_cfg, w0, mag, 1.0 / TABLE2_2X2[mag])
    measured, k = _simulated_variance(cfg, w, seed=int(mag * 10) + 1)
    assert wfs_slope_noise(cfg, w).xx[k] == pytest.approx(measured, rel=0.10)


@pytest.mark.parametrize("mag", _sweep([14.0, 16.0, 18.0], (18.0,)))
def test_high_read_noise_in_a_wider_window_matches_pixel_spots(morfeo_cfg, mag):
    """LOWFS1 with 3 e⁻ read noise in a configured 5-pixel window."""
    w1 = next(w for w in morfeo_cfg.wfs if w.name == "LOWFS1")
    w1 = w1.model_copy(update={"read_noise_e": 3.0})
    c1 = morfeo_cfg.model_copy(
        update={
            "wfs": tuple(w1 if v.name == w1.name else v for v in morfeo_cfg.wfs),
            "ngs_centroiding": morfeo_cfg.ngs_centroiding.model_copy(
                update={"window_pixels": {"LOWFS1": 5}}
            ),
        }
    )
    c1, w1 = _with_magnitude(c1, w1, mag)
    assert ngs_window_pixels(c1, w1) == 5
    measured, _ = _simulated_variance(c1, w1, seed=int(mag * 10) + 2)
    assert wfs_slope_noise(c1, w1).xx[0] == pytest.approx(measured, rel=0.10)


@pytest.mark.parametrize("mag", _sweep([17.0, 18.0, 19.0, 20.0], (20.0,)))
def test_ref_noise_matches_pixel_spots(morfeo_cfg, mag):
    """Seeing-limited Ref spots (R band) at the seed Table 3 integration times."""
    w0 = next(w for w in morfeo_cfg.wfs if w.name == "REFWFS1")
    cfg, w = _with_magnitude(morfeo_cfg, w0, mag, 1.0 / TABLE3[mag])
    measured, k = _simulated_variance(cfg, w, seed=int(mag * 10) + 3)
    assert wfs_slope_noise(cfg, w).xx[k] == pytest.approx(measured, rel=0.10)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "mag", "t_int"), [("LOWFS3", 20.0, 4e-3), ("REFWFS1", 21.0, 72e-3)]
)
def test_below_the_flux_snr_floor_the_model_is_flagged_and_a_lower_bound(
    morfeo_cfg, name, mag, t_int
):
    """Too few photons for the window's noise: flagged, and the true CoG is noisier."""
    w0 = next(w for w in morfeo_cfg.wfs if w.name == name)
    cfg, w = _with_magnitude(morfeo_cfg, w0, mag, 1.0 / t_int)
    k, area = _best_lit(cfg, w)
    star = next(s for s in cfg.ngs if s.name == w.source)
    n_ph = ngs_photons(star.magnitudes[w.band], w.band, area, t_int, w.throughput)
    sky = ngs_photons(cfg.ngs_centroiding.sky_mag_arcsec2[w.band], w.band, area, t_int, 1.0)
    c = windowed_cog_noise(
        n_ph,
        default_spot_fwhm_rad(cfg, w),
        w.pixel_scale_arcsec * ARCSEC,
        ngs_window_pixels(cfg, w),
        w.read_noise_e,
        sky * w.throughput * w.pixel_scale_arcsec**2,
    )
    assert c.flux_snr < MIN_FLUX_SNR
    measured, k2 = _simulated_variance(cfg, w, seed=7)
    assert k2 == k and wfs_slope_noise(cfg, w).xx[k] < measured


def test_the_window_not_the_detector_sets_the_lo_noise(morfeo_cfg):
    """LOWFS1 (258 × 258 px) at H 16, 2 ms: well under 1 mas, as a windowed CoG gives."""
    w0 = next(w for w in morfeo_cfg.wfs if w.name == "LOWFS1")
    cfg, w = _with_magnitude(morfeo_cfg, w0, 16.0)
    assert w.frame_rate_hz == 500.0 and w.pixels_per_subap == 258
    assert ngs_window_pixels(cfg, w) == 3  # 2 FWHM of a λ/D spot at 7 mas pixels
    assert math.sqrt(wfs_slope_noise(cfg, w).xx[0]) < 1e-3 * ARCSEC
    bigger = cfg.model_copy(
        update={
            "ngs_centroiding": cfg.ngs_centroiding.model_copy(
                update={"window_pixels": {"LOWFS1": 41}}
            )
        }
    )
    assert wfs_slope_noise(bigger, w).xx[0] > 2 * wfs_slope_noise(cfg, w).xx[0]


def _keys(cfg):
    items = plan(cfg, default_graph(), _NoStore(), None, elevation_nodes(cfg)[:1])
    out: dict[str, set[str]] = {}
    for it in items:
        out.setdefault(it.stage.name, set()).add(it.key)
    return out


class _NoStore:
    def has(self, key: str) -> bool:
        return False


def test_a_changed_window_rebuilds_exactly_the_ngs_products(mini_cfg):
    win = mini_cfg.ngs_centroiding.model_copy(update={"window_pixels": {"LOWFS1": 9}})
    k0, k1 = _keys(mini_cfg), _keys(mini_cfg.model_copy(update={"ngs_centroiding": win}))
    changed = {n for n in k0 if k0[n] != k1[n]}
    assert {"lo_reconstructor", "multirate_lut"} <= changed
    # the LGS chain, the modes, the controllers and the NCPA LUT do not read the window
    lgs = {"layer_interaction", "interaction", "reconstructor", "ttf_filter", "modal_bases"}
    lgs |= {"command_matrix", "slope_space_matrix", "projection", "temporal_filters"}
    assert lgs.isdisjoint(changed), lgs & changed
    ref = mini_cfg.ngs_centroiding.model_copy(update={"window_pixels": {"REFWFS1": 6}})
    k2 = _keys(mini_cfg.model_copy(update={"ngs_centroiding": ref}))
    assert {"ref_reconstructor", "ref_gain_lut"} <= {n for n in k0 if k0[n] != k2[n]}
