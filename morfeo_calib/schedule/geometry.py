"""Pointing geometry over time: elevation, azimuth, parallactic angle and their rates.

Astropy does the astronomy: UTC → UT1/TT time scales, the target's apparent place (TETE:
precession, nutation, aberration, topocentric) and the local apparent sidereal time, at
a coarse set of instants; refraction is off (geometric elevation). The hour angle
``H = LAST − α_app`` is linear in time to 1e-9 rad over minutes, so it and the apparent
declination are interpolated onto the requested instants, and the alt-az quantities
follow in closed form:

* elevation ``h``: ``sin h = sin φ sin δ + cos φ cos δ cos H``;
* azimuth ``A`` (from north through east): ``atan2(−cos δ sin H, sin δ cos φ − cos δ sin φ cos H)``;
* parallactic angle ``q`` (at the target, from the direction of the north celestial pole
  to that of the zenith, positive west of the meridian, ``H > 0``):
  ``atan2(sin H, tan φ cos δ − sin δ cos H)``;
* rates, with ``ω`` the Earth's rotation rate relative to the equinox:
  ``dh/dt = ω cos φ sin A`` and ``dq/dt = −ω cos φ cos A / cos h`` [rad/s].

At MORFEO's Nasmyth focus the pupil image rotates relative to the instrument by the
elevation, ``pupil_rotation = s·h`` (``s`` = ``schedule.nasmyth_sign``), and the field by
``q + s·h``. The LGS WFS de-rotator keeps pupil, LGS and M4 fixed relative to each other,
so the post-focal DMs turn relative to the LGS WFSs by ``s·(h − h_ref)``
(:func:`pfdm_rotation_rad`), while the NGS asterism turns in that pupil frame by the
parallactic angle ``q`` (the *field rotation*, :mod:`morfeo_calib.schedule.conditions`).

Angles are radians and times seconds in every function below; UTC instants are astropy
``Time`` objects. Beyond the IERS tables astropy's UT1 − UTC is taken as 0 (< 0.9 s, i.e.
< 0.004° of hour angle).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

#: Earth's rotation rate relative to the equinox [rad/s] (d LAST / dt, IERS 2010).
OMEGA_EARTH = 7.2921158553e-5

#: Spacing of the instants at which astropy is evaluated [s]; H and δ are interpolated.
ASTROPY_SAMPLE_S = 300.0


@dataclass(frozen=True)
class SiteLocation:
    """Geodetic site: latitude and longitude (east positive) [rad], altitude [m]."""

    latitude: float
    longitude: float
    altitude_m: float

    @classmethod
    def from_config(cls, site) -> SiteLocation:
        return cls(
            math.radians(site.latitude_deg), math.radians(site.longitude_deg), site.altitude_m
        )


@dataclass(frozen=True)
class Target:
    """A sidereal target: ICRS right ascension and declination [rad]."""

    ra: float
    dec: float

    @classmethod
    def from_degrees(cls, ra_deg: float, dec_deg: float) -> Target:
        return cls(math.radians(ra_deg), math.radians(dec_deg))

    @classmethod
    def parse(cls, ra: str | float, dec: str | float) -> Target:
        """A target from decimal degrees (``"150.25"``) or sexagesimal text: right
        ascension in hours (``"10:01:00.5"``, ``"10h01m00.5s"``), declination in degrees
        (``"-30:00:00"``, ``"-30d00m00s"``). ``ValueError`` naming the coordinate for an
        unreadable value or one outside RA [0°, 360°), Dec [−90°, 90°]."""
        ra_deg = _angle_deg(ra, "RA", hours=True)
        dec_deg = _angle_deg(dec, "Dec", hours=False)
        if not 0.0 <= ra_deg < 360.0:
            raise ValueError(f"RA must be in [0, 360) degrees (got {ra!s})")
        if not -90.0 <= dec_deg <= 90.0:
            raise ValueError(f"Dec must be in [-90, 90] degrees (got {dec!s})")
        return cls.from_degrees(ra_deg, dec_deg)


def _angle_deg(value: str | float, what: str, hours: bool) -> float:
    """Degrees of a decimal-degree number or a sexagesimal string (hours for RA)."""
    text = str(value).strip()
    try:
        deg = float(text)
    except ValueError:
        deg = math.nan
        if any(c in text for c in ":hdms° '\""):
            from astropy.coordinates import Angle
            from astropy.units import UnitsError, hourangle
            from astropy.units import deg as u_deg

            with warnings.catch_warnings():
                warnings.simplefilter("error")  # astropy warns on 24 h or 60 min: refuse
                try:
                    angle = Angle(text, unit=hourangle if hours else u_deg)
                    deg = float(angle.to_value(u_deg))
                except (ValueError, UnitsError, Warning):
                    deg = math.nan
    if not math.isfinite(deg):
        form = "10:30:00 or 10h30m00s (hours)" if hours else "-30:00:00 or -30d00m00s"
        raise ValueError(f"{what} must be decimal degrees or sexagesimal ({form}) (got {text!r})")
    return deg


@dataclass(frozen=True)
class Track:
    """Geometry at the instants ``t0 + seconds`` (arrays of the same length).

    ``hour_angle``, ``dec`` (apparent), ``elevation``, ``azimuth``, ``parallactic``
    [rad]; ``elevation_rate`` and ``parallactic_rate`` [rad/s]; ``pupil_rotation``
    (``s·h``) and ``nasmyth_field_rotation`` (``q + s·h``) [rad].
    """

    t0: object  # astropy Time (scalar, UTC)
    seconds: np.ndarray
    hour_angle: np.ndarray
    dec: np.ndarray
    elevation: np.ndarray
    azimuth: np.ndarray
    parallactic: np.ndarray
    elevation_rate: np.ndarray
    parallactic_rate: np.ndarray
    pupil_rotation: np.ndarray
    nasmyth_field_rotation: np.ndarray

    def times(self):
        """The instants as an astropy ``Time`` array (UTC)."""
        import astropy.units as u

        return self.t0 + self.seconds * u.s


# ----------------------------------------------------------------- closed forms


def altaz(hour_angle, dec, latitude):
    """Elevation, azimuth (north through east) and parallactic angle [rad] from ``H, δ, φ``."""
    h_, d, p = np.asarray(hour_angle, float), np.asarray(dec, float), float(latitude)
    sin_el = np.sin(p) * np.sin(d) + np.cos(p) * np.cos(d) * np.cos(h_)
    el = np.arcsin(np.clip(sin_el, -1.0, 1.0))
    az = np.arctan2(
        -np.cos(d) * np.sin(h_), np.sin(d) * np.cos(p) - np.cos(d) * np.sin(p) * np.cos(h_)
    )
    q = np.arctan2(np.sin(h_), np.tan(p) * np.cos(d) - np.sin(d) * np.cos(h_))
    return el, np.mod(az, 2 * np.pi), q


def parallactic_from_altaz(elevation, azimuth, latitude):
    """Parallactic angle [rad] from elevation, azimuth and latitude only (sine and
    four-part rules of the pole–zenith–target triangle): an independent route to ``q``."""
    h_, a, p = np.asarray(elevation, float), np.asarray(azimuth, float), float(latitude)
    return np.arctan2(
        -np.sin(a) * np.cos(p), np.sin(p) * np.cos(h_) - np.cos(p) * np.sin(h_) * np.cos(a)
    )


def elevation_rate(azimuth, latitude):
    """``dh/dt = ω cos φ sin A`` [rad/s] (positive while rising, in the east)."""
    return OMEGA_EARTH * math.cos(latitude) * np.sin(np.asarray(azimuth, float))


def parallactic_rate(elevation, azimuth, latitude):
    """``dq/dt = −ω cos φ cos A / cos h`` [rad/s]; it diverges at the zenith."""
    h_, a = np.asarray(elevation, float), np.asarray(azimuth, float)
    return -OMEGA_EARTH * math.cos(latitude) * np.cos(a) / np.cos(h_)


def max_elevation_rate(latitude: float) -> float:
    """Largest ``|dh/dt|`` at the site [rad/s]: ``ω cos φ``, on the prime vertical
    (reachable at any zenith angle by some declination)."""
    return OMEGA_EARTH * math.cos(latitude)


def transit_parallactic_rate(latitude: float, zenith_distance: float) -> float:
    """``|dq/dt|`` [rad/s] at meridian transit ``zenith_distance`` [rad] from the zenith:
    ``ω cos φ / sin z`` (the fastest field rotation of the night for that target)."""
    return OMEGA_EARTH * math.cos(latitude) / math.sin(zenith_distance)


def pfdm_rotation_rad(elevation, reference_elevation: float, sign: int = 1):
    """Rotation of the post-focal DMs relative to the LGS WFSs [rad]: ``s·(h − h_ref)``."""
    return sign * (np.asarray(elevation, float) - reference_elevation)


# ----------------------------------------------------------------- astropy


def _astropy_hour_angle(target: Target, site: SiteLocation, times):
    """Apparent hour angle and declination [rad] at the astropy ``times`` (astropy)."""
    import astropy.units as u
    from astropy.coordinates import TETE, EarthLocation, SkyCoord
    from astropy.utils import iers

    loc = EarthLocation.from_geodetic(
        site.longitude * u.rad, site.latitude * u.rad, site.altitude_m * u.m
    )
    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("iers_degraded_accuracy", "ignore"),
    ):
        app = SkyCoord(ra=target.ra * u.rad, dec=target.dec * u.rad, frame="icrs").transform_to(
            TETE(obstime=times, location=loc)
        )
        last = times.sidereal_time("apparent", longitude=site.longitude * u.rad)
    ha = np.asarray(last.rad) - np.asarray(app.ra.rad)
    return np.unwrap(np.mod(ha + np.pi, 2 * np.pi) - np.pi), np.asarray(app.dec.rad)


def track(target: Target, site: SiteLocation, t0, seconds, nasmyth_sign: int = 1) -> Track:
    """The pointing geometry at ``t0 + seconds`` (``t0`` an astropy UTC ``Time``)."""
    import astropy.units as u

    s = np.asarray(seconds, dtype=float)
    if s.ndim != 1 or s.size == 0:
        raise ValueError("seconds must be a non-empty 1-D array")
    lo, hi = float(s.min()), float(s.max())
    n = max(2, int(math.ceil((hi - lo) / ASTROPY_SAMPLE_S)) + 1)
    knots = np.linspace(lo, hi if hi > lo else lo + 1.0, n)
    ha_k, dec_k = _astropy_hour_angle(target, site, t0 + knots * u.s)
    ha = np.interp(s, knots, ha_k)
    dec = np.interp(s, knots, dec_k)
    el, az, q = altaz(ha, dec, site.latitude)
    return Track(
        t0=t0,
        seconds=s,
        hour_angle=ha,
        dec=dec,
        elevation=el,
        azimuth=az,
        parallactic=q,
        elevation_rate=elevation_rate(az, site.latitude),
        parallactic_rate=parallactic_rate(el, az, site.latitude),
        pupil_rotation=nasmyth_sign * el,
        nasmyth_field_rotation=q + nasmyth_sign * el,
    )


def sun_elevation(site: SiteLocation, t0, seconds) -> np.ndarray:
    """Geometric elevation of the Sun's centre [rad] at ``t0 + seconds`` (astropy)."""
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, get_sun
    from astropy.utils import iers

    loc = EarthLocation.from_geodetic(
        site.longitude * u.rad, site.latitude * u.rad, site.altitude_m * u.m
    )
    times = t0 + np.asarray(seconds, float) * u.s
    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("iers_degraded_accuracy", "ignore"),
    ):
        aa = get_sun(times).transform_to(AltAz(obstime=times, location=loc, pressure=0 * u.hPa))
    return np.asarray(aa.alt.rad)
