"""Pointing geometry against independent routes: astropy's full AltAz transform
(refraction off) and the closed-form hour-angle formulae, over a night at Armazones."""

from __future__ import annotations

import math

import numpy as np
import pytest

astropy = pytest.importorskip("astropy")

import astropy.units as u  # noqa: E402
from astropy.coordinates import AltAz, EarthLocation, SkyCoord  # noqa: E402
from astropy.time import Time  # noqa: E402

from morfeo_calib.config.models import Site  # noqa: E402
from morfeo_calib.schedule import geometry as g  # noqa: E402

SITE = g.SiteLocation.from_config(Site())
T0 = Time("2026-12-17T00:30:00", scale="utc")
SECONDS = np.arange(0.0, 9.5 * 3600.0, 600.0)


@pytest.fixture(scope="module", params=[(30.0, -30.0), (120.0, -60.0), (80.0, 5.0)])
def night(request):
    ra, dec = request.param
    tr = g.track(g.Target.from_degrees(ra, dec), SITE, T0, SECONDS)
    loc = EarthLocation.from_geodetic(
        SITE.longitude * u.rad, SITE.latitude * u.rad, SITE.altitude_m * u.m
    )
    times = T0 + SECONDS * u.s
    aa = SkyCoord(ra=ra * u.deg, dec=dec * u.deg).transform_to(
        AltAz(obstime=times, location=loc, pressure=0 * u.hPa)
    )
    return tr, aa


def test_elevation_and_azimuth_match_astropy_altaz(night):
    tr, aa = night
    assert np.max(np.abs(np.degrees(tr.elevation) - aa.alt.deg)) < 0.01
    up = aa.alt.deg < 89.0  # azimuth is ill-defined at the zenith
    daz = (np.degrees(tr.azimuth) - aa.az.deg + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(daz[up] * np.cos(aa.alt.rad[up]))) < 0.01


def test_parallactic_angle_matches_the_altaz_route(night):
    """q from the hour angle vs q from astropy's own elevation and azimuth."""
    tr, aa = night
    q_altaz = g.parallactic_from_altaz(aa.alt.rad, aa.az.rad, SITE.latitude)
    dq = (np.degrees(tr.parallactic - q_altaz) + 180.0) % 360.0 - 180.0
    up = aa.alt.deg < 89.0
    assert np.max(np.abs(dq[up])) < 0.01


def test_rates_are_the_time_derivatives():
    tr = g.track(g.Target.from_degrees(30.0, -30.0), SITE, T0, np.arange(0.0, 7200.0, 1.0))
    el_fd = np.gradient(tr.elevation, tr.seconds)
    q_fd = np.gradient(np.unwrap(tr.parallactic), tr.seconds)
    inner = slice(5, -5)
    assert np.allclose(tr.elevation_rate[inner], el_fd[inner], rtol=1e-4, atol=1e-9)
    assert np.allclose(tr.parallactic_rate[inner], q_fd[inner], rtol=1e-4, atol=1e-9)


def test_meridian_transit_values():
    """At transit H = 0: h = 90° − |φ − δ|, q = 0 or 180°, dq/dt = ω cos φ / sin z."""
    lat = SITE.latitude
    for dec_deg in (-60.0, -30.0, 10.0):
        d = math.radians(dec_deg)
        el, _, q = g.altaz(0.0, d, lat)
        assert float(el) == pytest.approx(math.pi / 2 - abs(lat - d), abs=1e-12)
        assert abs(math.sin(float(q))) < 1e-12
        _, az, _ = g.altaz(1e-7, d, lat)
        rate = abs(float(g.parallactic_rate(el, az, lat)))
        assert rate == pytest.approx(g.transit_parallactic_rate(lat, abs(lat - d)), rel=1e-5)


def test_nasmyth_rotations():
    tr = g.track(g.Target.from_degrees(30.0, -30.0), SITE, T0, SECONDS, nasmyth_sign=-1)
    assert np.allclose(tr.pupil_rotation, -tr.elevation)
    assert np.allclose(tr.nasmyth_field_rotation, tr.parallactic - tr.elevation)
    assert np.allclose(g.pfdm_rotation_rad(tr.elevation, 1.0, -1), 1.0 - tr.elevation)
