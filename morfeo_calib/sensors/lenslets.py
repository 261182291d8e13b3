"""Shack-Hartmann lenslet grids, the pupil image on them, and valid-subaperture selection.

The lenslet array has ``n`` × ``n`` square lenslets spanning the pupil diameter ``D``
(pitch ``d = D/n``), centred on the optical axis and rotated by ``rotation`` [rad]
with respect to the pupil (positive from +x towards +y). Subaperture ``(i, j)`` is row
``i`` (axis 0, y) and column ``j`` (axis 1, x) of the lenslet grid; the row-major index
``i·n + j`` orders the valid subapertures in slope vectors (DESIGN.md conventions).

**Pupil registration** (:class:`PupilImage`, seed Sec. "WFS Pupil Image Control"). The
lenslet frame ``(u, v)`` is measured in metres *at pupil scale* (nominal pitch
``d = D/n``). The pupil point ``p = (x, y)`` [m] is imaged on the lenslet array at

    ``(u, v) = S · R(−rotation) · p + d · (shift_x, shift_y)``,
    ``S = [[1 + m + a0,  a45], [a45,  1 + m − a0]]``

— first the lenslet rotation, then the stretch ``S`` (``m`` = ``magnification``: the
pupil image is ``1 + m`` times its nominal size on the lenslets; ``a0`` stretches it
along u and compresses along v, ``a45`` along the ±45° diagonals of the lenslet axes),
then the shift, in **fractions of a subaperture** along the lenslet axes u and v
(positive: the pupil image moves towards +u / +v, so the pupil centre falls at
``d·(shift_x, shift_y)``). The identity (all zero) is the nominal registration.
:meth:`LensletGrid.to_pupil` is the inverse map, ``p = R(rotation) · S⁻¹ · ((u, v) −
d·shift)``: the point of the pupil a lenslet-frame point looks at.

Slopes are mean gradients along the lenslet axes u, v in that frame: a pupil image
magnified by ``1 + m`` reads an OPD tilt ``t`` [rad] of the pupil as ``t/(1 + m)`` (the
Lagrange invariant: a larger pupil image sees smaller angles), which is what the
interaction model computes by differentiating along u, v.

A subaperture is *valid* when the illuminated fraction of its area — the pupil
transmission averaged over ``oversampling``² points on a regular sub-grid — is at least
the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from morfeo_calib.optics.affine import symmetric_stretch
from morfeo_calib.optics.pupil import PupilGeometry


@dataclass(frozen=True)
class PupilImage:
    """Registration of the pupil image on a lenslet array (module docstring).

    ``shift_x``/``shift_y``: displacement of the pupil image along the lenslet axes u/v
    in fractions of a subaperture; ``magnification``, ``anamorphosis_0``,
    ``anamorphosis_45``: dimensionless, the stretch ``S`` of the image.
    """

    shift_x: float = 0.0
    shift_y: float = 0.0
    magnification: float = 0.0
    anamorphosis_0: float = 0.0
    anamorphosis_45: float = 0.0

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def values(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.parameter_names()], dtype=float)

    @property
    def is_identity(self) -> bool:
        return all(getattr(self, n) == 0.0 for n in self.parameter_names())

    def stretch(self) -> np.ndarray:
        """The symmetric stretch ``S`` (2×2) of the image, in the lenslet axes."""
        return symmetric_stretch(self.magnification, self.anamorphosis_0, self.anamorphosis_45)


@dataclass(frozen=True)
class LensletGrid:
    """A square lenslet grid: ``n`` across the ``diameter`` [m], rotated by ``rotation``
    [rad], with the pupil imaged on it as ``pupil_image`` says (module docstring)."""

    n: int
    diameter: float
    rotation: float = 0.0
    pupil_image: PupilImage = PupilImage()

    @property
    def pitch(self) -> float:
        return self.diameter / self.n

    def centres_local(self) -> tuple[np.ndarray, np.ndarray]:
        """Subaperture centres in the lenslet frame, each of shape (n, n) [m]."""
        c = (np.arange(self.n) - 0.5 * (self.n - 1)) * self.pitch
        return np.meshgrid(c, c)  # (xx, yy): xx varies along axis 1

    def pupil_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, b)`` of the affine map lenslet frame → pupil frame, ``p = A (u, v) + b``."""
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        rot = np.array([[c, -s], [s, c]])
        if self.pupil_image.is_identity:
            return rot, np.zeros(2)
        a = rot @ np.linalg.inv(self.pupil_image.stretch())
        shift = self.pitch * np.array([self.pupil_image.shift_x, self.pupil_image.shift_y])
        return a, -a @ shift

    def to_pupil(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map lenslet-frame coordinates (u, v) to pupil coordinates (x, y) [m]."""
        if self.pupil_image.is_identity:
            c, s = np.cos(self.rotation), np.sin(self.rotation)
            return c * u - s * v, s * u + c * v
        a, b = self.pupil_matrix()
        return a[0, 0] * u + a[0, 1] * v + b[0], a[1, 0] * u + a[1, 1] * v + b[1]

    def from_pupil(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map pupil coordinates (x, y) [m] to where they are imaged in the lenslet frame."""
        a, b = self.pupil_matrix()
        ai = np.linalg.inv(a)
        x0, y0 = np.asarray(x, dtype=float) - b[0], np.asarray(y, dtype=float) - b[1]
        return ai[0, 0] * x0 + ai[0, 1] * y0, ai[1, 0] * x0 + ai[1, 1] * y0

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Pupil points the subaperture centres look at, each of shape (n, n) [m]."""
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
