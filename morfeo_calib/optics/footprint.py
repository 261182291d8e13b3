"""Source footprints on planes conjugated at a distance along the line of sight.

A source in direction θ = (θx, θy) [rad] at range ``H`` [m] (``inf`` for a natural guide
star) illuminates, on a plane at distance ``h`` [m] along the line of sight, a disc whose
centre is shifted by ``θ·h`` and whose diameter is ``D·(1 − h/H)`` (cone compression).
The meta-pupil of a plane is the disc that contains every footprint of every source in
the technical field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Footprint:
    """Footprint of a source on a plane: centre (x, y) [m] and diameter [m]."""

    x: float
    y: float
    diameter: float

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter


def cone_compression(distance: float, source_range: float) -> float:
    """Scale factor ``1 − h/H`` of a cone from a source at range ``H`` (``inf``: 1)."""
    if math.isinf(source_range):
        return 1.0
    if distance >= source_range:
        raise ValueError(f"plane at {distance} m is beyond the source at {source_range} m")
    return 1.0 - distance / source_range


def footprint(
    diameter: float, theta_x: float, theta_y: float, source_range: float, distance: float
) -> Footprint:
    """Footprint of the telescope pupil (diameter [m]) on the plane at ``distance`` [m]."""
    k = cone_compression(distance, source_range)
    return Footprint(theta_x * distance, theta_y * distance, diameter * k)


def metapupil_diameter(diameter: float, fov_radius: float, distance: float) -> float:
    """Diameter [m] of the disc covering all directions within ``fov_radius`` [rad]."""
    return diameter + 2.0 * fov_radius * distance
