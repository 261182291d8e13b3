"""Unit conversions, applied once at the edges (configuration load, reports).

Inside the package every quantity is SI: metres, radians, seconds, hertz. Configuration
fields carry their unit in their name (``radius_arcsec``, ``altitude_m``, ``rate_hz``)
and are converted with the constants below.
"""

from __future__ import annotations

import math

ARCSEC = math.pi / (180.0 * 3600.0)  #: one arcsecond in radians
MAS = ARCSEC / 1000.0  #: one milliarcsecond in radians
DEG = math.pi / 180.0  #: one degree in radians
NM = 1e-9  #: one nanometre in metres
KM = 1e3  #: one kilometre in metres
MS = 1e-3  #: one millisecond in seconds


def arcsec_to_rad(x: float) -> float:
    return x * ARCSEC


def rad_to_arcsec(x: float) -> float:
    return x / ARCSEC


def deg_to_rad(x: float) -> float:
    return x * DEG


def polar_to_xy(radius: float, position_angle_rad: float) -> tuple[float, float]:
    """Sky direction convention: (θx, θy) = r·(cos PA, sin PA).

    x is array axis 1 (columns), y is array axis 0 (rows); angles are positive from +x
    towards +y.
    """
    return radius * math.cos(position_angle_rad), radius * math.sin(position_angle_rad)
