"""NGS acquisition on the runner's own pixel frames: the seed's case (R 21.5, 1.1″,
Moon 30°, 1 s: RMS centre error 0.5 pixel), brighter stars better, a too-faint star said
so, the fitted centre against a brute-force least-squares fit written here, and the
co-added frame the same random image as the sum of the subapertures' frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.ngs import acquisition as acq
from morfeo_calib.ngs.sky import sky_brightness
from morfeo_calib.runner.ngs_frames import NGSFrameModel, frame_model
from tests.conftest import MORFEO

#: the seed's sky: full Moon 30° from the target, target at 30° zenith distance
SEED_SKY_R = sky_brightness("R", 1.0, 30.0, 30.0)


@pytest.fixture(scope="module")
def ref_wfs() -> NGSFrameModel:
    return frame_model(load_config(MORFEO), "REFWFS1", seeing_arcsec=1.1,
                       sky_mag_arcsec2=SEED_SKY_R)  # fmt: skip


@pytest.mark.slow
def test_the_seeds_case_gives_half_a_pixel_and_every_star_in_the_lo_field(ref_wfs):
    st = acq.acquisition_statistics(ref_wfs, 21.5, 200, lo_fov_arcsec=1.8, seed=11)
    assert st.verdict == "acquired"
    # per axis, as a centroid error is quoted; the radial figure is √2 larger
    assert 0.35 <= st.rms_error_per_axis_px <= 0.65, st
    assert st.inside_lo_field_fraction >= 0.99


@pytest.mark.slow
def test_brighter_stars_are_acquired_better_and_a_too_faint_one_is_said_so(ref_wfs):
    errors = [acq.acquisition_statistics(ref_wfs, m, 40, 1.8, seed=3).rms_error_per_axis_px
              for m in (19.0, 20.0, 21.0)]  # fmt: skip
    assert errors == sorted(errors) and errors[0] < 0.5 * errors[-1]
    faint = acq.acquisition_statistics(ref_wfs, 23.5, 30, 1.8, seed=3)
    assert faint.verdict == "too faint"


def test_a_frame_without_a_star_is_not_acquired(ref_wfs):
    rng = np.random.default_rng(0)
    sky = ref_wfs.valid.sum() * ref_wfs.sky_electrons_per_pixel()
    read = ref_wfs.coadded_read_noise_e
    for _ in range(10):
        frame = rng.poisson(np.full((28, 28), sky)) + rng.normal(0, read, (28, 28))
        fit = acq.fit_spot(frame, 6.1, read)
        assert not fit.valid and fit.x is None and fit.reason


def _brute_force_centre(image, fit, read):
    """Weighted least squares over a fine (x₀, y₀) grid, flux and sky solved linearly at
    each point, the fitted width held (the model written out here, not the package's)."""
    ny, nx = image.shape
    yc, xc = np.indices(image.shape, dtype=float)
    xc -= (nx - 1) / 2
    yc -= (ny - 1) / 2
    alpha = fit.fwhm / (2 * math.sqrt(2 ** (1 / fit.beta) - 1))
    sub = (np.arange(3) - 1) / 3
    var = image.clip(1.0) + read**2
    best = (np.inf, None)
    for x0 in fit.x + np.arange(-0.25, 0.2501, 0.01):
        for y0 in fit.y + np.arange(-0.25, 0.2501, 0.01):
            prof = np.zeros(image.shape)
            for dx in sub:
                for dy in sub:
                    r2 = ((xc + dx - x0) ** 2 + (yc + dy - y0) ** 2) / alpha**2
                    prof += (1 + r2) ** (-fit.beta)
            a = np.column_stack([prof.ravel(), np.ones(image.size)]) / np.sqrt(var.ravel())[:, None]
            b = image.ravel() / np.sqrt(var.ravel())
            coef, *_ = np.linalg.lstsq(a, b, rcond=None)
            chi2 = float(np.sum((a @ coef - b) ** 2))
            if chi2 < best[0]:
                best = (chi2, (x0, y0))
    return best[1]


@pytest.mark.slow
def test_fitted_centres_agree_with_a_brute_force_fit_within_five_hundredths_of_a_pixel(ref_wfs):
    rng = np.random.default_rng(7)
    read = ref_wfs.coadded_read_noise_e
    for truth in ([0.2, -0.3], [-0.6, 0.1], [0.05, 0.7]):
        image = ref_wfs.coadded(np.array(truth), 20.5, rng)
        fit = acq.fit_spot(image, 6.1, read)
        assert fit.valid, fit.reason
        bx, by = _brute_force_centre(image, fit, read)
        assert abs(bx - fit.x) <= 0.05 and abs(by - fit.y) <= 0.05, (fit.x, fit.y, bx, by)


def test_coadded_frame_is_the_sum_of_the_subaperture_frames_in_distribution():
    cfg = load_config(MORFEO)
    model = frame_model(cfg, "REFWFS1", seeing_arcsec=1.1, sky_mag_arcsec2=19.0)
    model = NGSFrameModel(**{**{k: getattr(model, k) for k in (
        "telescope_diameter_m", "obstruction", "n_subap", "pixels_per_subap",
        "pixel_scale_arcsec", "wavelength_nm", "band", "throughput", "read_noise_e",
        "illumination_threshold", "integration_time_s", "seeing_arcsec", "sky_mag_arcsec2")},
        "subaperture_jitter_arcsec": 0.0})  # fmt: skip
    star = np.array([0.3, -0.2])
    n = 150
    a = np.array([model.coadded(star, 17.0, np.random.default_rng(i)) for i in range(n)])
    b = np.array([model.subaperture_frames(star, 17.0, np.random.default_rng(10_000 + i)).sum(0)
                  for i in range(n)])  # fmt: skip
    mean_a, mean_b = a.mean(0), b.mean(0)
    se = np.sqrt((a.var(0) + b.var(0)) / n)
    assert np.mean(np.abs(mean_a - mean_b) / se) < 1.0  # |z| averages 0.8 for equal means
    assert np.median(a.var(0) / b.var(0)) == pytest.approx(1.0, abs=0.1)
