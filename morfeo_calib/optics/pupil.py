"""Telescope pupil: an analytic annulus with spiders, and its sampled mask.

Coordinates are metres in the pupil plane, centred on the optical axis; ``x`` is array
axis 1 (columns) and ``y`` array axis 0 (rows). Spider ``k`` (0-based) is a straight
vane of full width ``spider_width`` from the centre outwards at angle
``spider_angle + 2πk/n_spiders`` (counted from +x towards +y); vanes are one-sided,
so six vanes at 60° spacing make the ELT's six-armed spider.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PupilGeometry:
    """Analytic description of an annular pupil with radial spider vanes (SI units)."""

    diameter: float
    obstruction_ratio: float = 0.0
    n_spiders: int = 0
    spider_width: float = 0.0
    spider_angle: float = 0.0

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    @property
    def inner_radius(self) -> float:
        return self.radius * self.obstruction_ratio

    def transmission(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean transmission at points (x, y) [m]: inside the annulus and off the vanes."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        r2 = x * x + y * y
        inside = (r2 <= self.radius**2) & (r2 >= self.inner_radius**2)
        if self.n_spiders and self.spider_width > 0:
            half = 0.5 * self.spider_width
            for k in range(self.n_spiders):
                a = self.spider_angle + 2.0 * np.pi * k / self.n_spiders
                c, s = np.cos(a), np.sin(a)
                along = x * c + y * s  # distance along the vane
                across = -x * s + y * c  # distance across it
                inside &= ~((along >= 0.0) & (np.abs(across) <= half))
        return inside

    def mask(self, n_samples: int) -> np.ndarray:
        """Pupil sampled on ``n_samples`` × ``n_samples`` pixel centres across the diameter."""
        x, y = pixel_centres(n_samples, self.diameter)
        return self.transmission(x[None, :], y[:, None])


def pixel_centres(n: int, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres of ``n`` pixels spanning ``width`` metres, symmetric about 0 (x and y alike)."""
    c = (np.arange(n) - 0.5 * (n - 1)) * (width / n)
    return c, c.copy()
