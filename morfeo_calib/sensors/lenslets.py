"""Shack-Hartmann lenslet grids and valid-subaperture selection.

The lenslet array has ``n`` × ``n`` square lenslets spanning the pupil diameter ``D``
(pitch ``d = D/n``), centred on the optical axis and rotated by ``rotation`` [rad]
with respect to the pupil (positive from +x towards +y). Subaperture ``(i, j)`` is row
``i`` (axis 0, y) and column ``j`` (axis 1, x) of the lenslet grid; the row-major index
``i·n + j`` orders the valid subapertures in slope vectors (DESIGN.md conventions).

A subaperture is *valid* when the illuminated fraction of its area — the pupil
transmission averaged over ``oversampling``² points on a regular sub-grid — is at least
the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morfeo_calib.optics.pupil import PupilGeometry


@dataclass(frozen=True)
class LensletGrid:
    """A square lenslet grid: ``n`` across the ``diameter`` [m], rotated by ``rotation`` [rad]."""

    n: int
    diameter: float
    rotation: float = 0.0

    @property
    def pitch(self) -> float:
        return self.diameter / self.n

    def centres_local(self) -> tuple[np.ndarray, np.ndarray]:
        """Subaperture centres in the lenslet frame, each of shape (n, n) [m]."""
        c = (np.arange(self.n) - 0.5 * (self.n - 1)) * self.pitch
        return np.meshgrid(c, c)  # (xx, yy): xx varies along axis 1

    def to_pupil(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map lenslet-frame coordinates (u, v) to pupil coordinates (x, y)."""
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return c * u - s * v, s * u + c * v

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Subaperture centres in the pupil frame, each of shape (n, n) [m]."""
        return self.to_pupil(*self.centres_local())


def illuminated_fraction(
    grid: LensletGrid, pupil: PupilGeometry, oversampling: int = 16
) -> np.ndarray:
    """Fraction of each subaperture's area inside the pupil, shape (n, n)."""
    uu, vv = grid.centres_local()
    off = (np.arange(oversampling) + 0.5) / oversampling - 0.5
    du, dv = np.meshgrid(off * grid.pitch, off * grid.pitch)
    u = uu[:, :, None, None] + du[None, None]
    v = vv[:, :, None, None] + dv[None, None]
    x, y = grid.to_pupil(u, v)
    return pupil.transmission(x, y).mean(axis=(2, 3))


def valid_subapertures(
    grid: LensletGrid, pupil: PupilGeometry, threshold: float = 0.5, oversampling: int = 16
) -> np.ndarray:
    """Boolean (n, n) map of the subapertures whose illuminated fraction ≥ ``threshold``."""
    frac = illuminated_fraction(grid, pupil, oversampling)
    return frac >= threshold - 1e-12
