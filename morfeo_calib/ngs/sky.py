"""Night-sky surface brightness with the Moon, per photometric band.

The moonlight is the model of Krisciunas & Schaefer (1991, PASP 103, 1033) in V:

    B_moon = f(ρ) · I* · 10^(−0.4 k X(Z_moon)) · [1 − 10^(−0.4 k X(Z))]   [nanoLambert]
    f(ρ)   = 10^5.36 (1.06 + cos²ρ) + 10^(6.15 − ρ/40)        (ρ: Moon–target separation, deg)
    I*     = 10^(−0.4 (3.84 + 0.026 |α| + 4·10⁻⁹ α⁴))          (α: phase angle, deg; 0 full)
    X(Z)   = (1 − 0.96 sin² Z)^(−1/2)

converted to V mag arcsec⁻² by ``V = (20.7233 − ln(B / 34.08)) / 0.92104``, with the
extinction ``k`` = :data:`EXTINCTION_V` (Cerro Paranal's V value, ESO). The illuminated
fraction ``p`` gives the phase angle ``α = arccos(2p − 1)``.

Assumptions, stated because no site measurement is at hand:

* The dark sky is Paranal's (Patat 2003 for U–I at solar minimum; ESO's ETC values for
  J, H, K), :data:`DARK_SKY` [mag arcsec⁻²].
* The moonlight in another band is the V figure shifted by the solar colour
  (:data:`SOLAR_COLOUR`, V − band): scattered moonlight is reflected sunlight (Rayleigh
  scattering makes it somewhat bluer; ignored).
* Without a Moon position the Moon is taken at the target's zenith distance.

The sky is the flux sum of the dark sky and the moonlight.
"""

from __future__ import annotations

import math

#: Dark-sky surface brightness at Paranal [mag arcsec⁻²] (see module docstring).
DARK_SKY = {"U": 22.3, "B": 22.6, "V": 21.6, "R": 20.9, "I": 19.7, "J": 16.5, "H": 14.4, "K": 13.0}
#: Colour of the Sun, V − band [mag] (moonlight in another band: V figure − colour).
SOLAR_COLOUR = {"U": -0.85, "B": -0.65, "V": 0.0, "R": 0.36, "I": 0.70, "J": 1.18,
                "H": 1.48, "K": 1.52}  # fmt: skip
#: V-band extinction coefficient [mag per airmass] (Paranal).
EXTINCTION_V = 0.12


def phase_angle_deg(illuminated_fraction: float) -> float:
    """Lunar phase angle α [deg] (0: full, 180: new) of an illuminated fraction in [0, 1]."""
    p = float(illuminated_fraction)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"moon phase must be an illuminated fraction in [0, 1], got {p!r}")
    return math.degrees(math.acos(2.0 * p - 1.0))


def _airmass_ks(zenith_deg: float) -> float:
    return (1.0 - 0.96 * math.sin(math.radians(zenith_deg)) ** 2) ** -0.5


def moonlight_nanolambert(
    illuminated_fraction: float,
    separation_deg: float,
    target_zenith_deg: float,
    moon_zenith_deg: float | None = None,
    extinction: float = EXTINCTION_V,
) -> float:
    """The Moon's scattered light at the target [nanoLambert] (KS91, module docstring);
    0 for a Moon below the horizon."""
    if not 0.0 < separation_deg <= 180.0:
        raise ValueError(f"moon separation must be in (0, 180] degrees, got {separation_deg!r}")
    if not 0.0 <= target_zenith_deg < 90.0:
        raise ValueError(
            f"target zenith distance must be in [0, 90) degrees, got {target_zenith_deg!r}"
        )
    zm = target_zenith_deg if moon_zenith_deg is None else float(moon_zenith_deg)
    if zm >= 90.0:
        return 0.0
    alpha = phase_angle_deg(illuminated_fraction)
    i_star = 10.0 ** (-0.4 * (3.84 + 0.026 * abs(alpha) + 4e-9 * alpha**4))
    rho = float(separation_deg)
    f_rho = 10.0**5.36 * (1.06 + math.cos(math.radians(rho)) ** 2) + 10.0 ** (6.15 - rho / 40.0)
    return (
        f_rho
        * i_star
        * 10.0 ** (-0.4 * extinction * _airmass_ks(zm))
        * (1.0 - 10.0 ** (-0.4 * extinction * _airmass_ks(target_zenith_deg)))
    )


def nanolambert_to_v_mag(b_nl: float) -> float:
    """V surface brightness [mag arcsec⁻²] of ``b_nl`` nanoLambert (KS91 eq. 1 inverse)."""
    return (20.7233 - math.log(b_nl / 34.08)) / 0.92104


def sky_brightness(
    band: str,
    illuminated_fraction: float = 0.0,
    separation_deg: float = 90.0,
    target_zenith_deg: float = 30.0,
    moon_zenith_deg: float | None = None,
) -> float:
    """Sky surface brightness in ``band`` [mag arcsec⁻²]: dark sky plus moonlight."""
    if band not in DARK_SKY:
        raise ValueError(f"no sky model for band {band!r}; known: {sorted(DARK_SKY)}")
    dark = 10.0 ** (-0.4 * DARK_SKY[band])
    b = moonlight_nanolambert(illuminated_fraction, separation_deg, target_zenith_deg,
                              moon_zenith_deg)  # fmt: skip
    moon = 0.0 if b <= 0.0 else 10.0 ** (-0.4 * (nanolambert_to_v_mag(b) - SOLAR_COLOUR[band]))
    return -2.5 * math.log10(dark + moon)
