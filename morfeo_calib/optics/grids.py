"""Regular grids of actuators (DMs) and zonal elements (reconstruction layers).

A square grid of pitch ``p`` centred on the axis, clipped to an annulus: an element is
kept when its centre lies within ``outer_radius + margin·p`` and outside
``inner_radius − margin·p`` (``margin`` = 0.5: elements whose influence reaches the
illuminated area are kept). Positions are returned as an (n, 2) array of (x, y) [m],
row-major (y slowest), x along array axis 1.
"""

from __future__ import annotations

import math

import numpy as np


def square_grid_positions(
    outer_radius: float, pitch: float, inner_radius: float = 0.0, margin: float = 0.5
) -> np.ndarray:
    """Centres (n, 2) [m] of the grid elements kept in the annulus (see module docstring)."""
    if pitch <= 0 or outer_radius <= 0:
        raise ValueError("pitch and outer_radius must be positive")
    half = math.ceil(outer_radius / pitch + margin) + 1
    c = np.arange(-half, half + 1) * pitch
    xx, yy = np.meshgrid(c, c)
    r = np.hypot(xx, yy)
    keep = r <= outer_radius + margin * pitch + 1e-12
    if inner_radius > 0:
        keep &= r >= inner_radius - margin * pitch - 1e-12
    return np.column_stack([xx[keep], yy[keep]])
