"""The moonlit sky (Krisciunas & Schaefer 1991) and its limits."""

from __future__ import annotations

import pytest

from morfeo_calib.ngs import sky


def test_new_moon_is_the_dark_sky():
    for band, dark in sky.DARK_SKY.items():
        assert sky.sky_brightness(band, 0.0, 60.0, 30.0) == pytest.approx(dark, abs=0.02)


def test_the_full_moon_30_degrees_away_brightens_v_to_about_18():
    # KS91's own Fig. 3 and the Paranal measurements (Patat 2003): a full Moon some
    # tens of degrees away gives V ≈ 17–19 mag arcsec⁻²
    v = sky.sky_brightness("V", 1.0, 30.0, 30.0)
    assert 17.0 <= v <= 19.0


def test_brighter_with_phase_and_nearer_moon():
    by_phase = [sky.sky_brightness("R", p, 30.0, 30.0) for p in (0.0, 0.25, 0.5, 0.75, 1.0)]
    assert by_phase == sorted(by_phase, reverse=True)
    by_separation = [
        sky.sky_brightness("R", 1.0, s, 30.0) for s in (10, 30, 60, 90)
    ]  # Rayleigh scattering rises again beyond 90°
    assert by_separation == sorted(by_separation)


def test_ks91_scattering_function_and_phase():
    # f(ρ) at ρ = 90°: 10^5.36·1.06 + 10^(6.15 − 2.25); I* at full Moon: 10^(−0.4·3.84)
    b = sky.moonlight_nanolambert(1.0, 90.0, 0.0, 0.0, extinction=0.172)
    x = 1.0  # airmass of the zenith in KS91's form
    expect = (
        (10**5.36 * 1.06 + 10 ** (6.15 - 90 / 40))
        * 10 ** (-0.4 * 3.84)
        * 10 ** (-0.4 * 0.172 * x)
        * (1 - 10 ** (-0.4 * 0.172 * x))
    )
    assert b == pytest.approx(expect, rel=1e-12)
    assert sky.phase_angle_deg(1.0) == 0.0 and sky.phase_angle_deg(0.0) == 180.0


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="illuminated fraction"):
        sky.sky_brightness("R", 1.5)
    with pytest.raises(ValueError, match="separation"):
        sky.sky_brightness("R", 0.5, 0.0)
    with pytest.raises(ValueError, match="no sky model"):
        sky.sky_brightness("Na")
    assert sky.moonlight_nanolambert(1.0, 30.0, 30.0, moon_zenith_deg=95.0) == 0.0
