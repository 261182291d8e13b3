"""Affine maps between the WFS, the pupil and a conjugate plane; DM mis-registration.

Frames (all metres, ``x`` along array axis 1, ``y`` along axis 0, angles positive from
+x towards +y):

* **lenslet frame** ``(u, v)`` of a WFS: the lenslet grid is axis-aligned in it
  (:class:`~morfeo_calib.sensors.lenslets.LensletGrid`); slopes are measured along
  ``u`` (x slopes) and ``v`` (y slopes);
* **pupil frame** ``(x, y)``: the telescope pupil; ``(x, y) = R(ρ)(u, v)`` for a lenslet
  array rotated by ``ρ`` and a nominal pupil image, ``R(ρ) S⁻¹ ((u, v) − d·shift)`` for a
  registered one (:class:`~morfeo_calib.sensors.lenslets.PupilImage`);
* **beam frame** of a plane at distance ``h`` along the line of sight: where the ray
  through pupil point ``p`` from a source in direction ``θ`` at range ``H`` crosses the
  plane, ``p_h = (1 − h/H) p + θ h`` (cone compression and shift,
  :mod:`morfeo_calib.optics.footprint`; ``H = ∞`` for an NGS);
* **DM frame** (or layer frame): the plane's own coordinates, in which its actuator
  (zonal element) positions and influence functions are defined.

Without mis-registration the beam and DM frames coincide. A :class:`Misregistration`
describes how the DM *appears displaced* to the WFS, in the DM plane, about the
plane's origin (the optical axis): the point of the DM at DM coordinates ``a`` (e.g. an
actuator) appears at beam coordinates

    ``F(a) = R(rotation) · S · a + (shift_x, shift_y)``,
    ``S = [[1 + m + a0,  a45], [a45,  1 + m − a0]]``

with ``m`` the radial magnification (0: none; the DM appears scaled by ``1 + m``),
``a0 = anamorphosis_0`` (stretch ``1 + m + a0`` along x and ``1 + m − a0`` along y) and
``a45 = anamorphosis_45`` (stretch ``1 + m + a45`` along the +45° diagonal and
``1 + m − a45`` along −45°). The stretch acts first, then the rotation, then the shift;
this is the sign convention of SynIM's and SPRINT's DM parameters (positive shift: the
DM moves towards +x/+y; positive rotation: it turns from +x towards +y). The map used to
evaluate the DM surface along a ray is the inverse, :meth:`Misregistration.beam_to_dm`,
``F⁻¹``: WFS-footprint (beam) coordinates → DM-plane coordinates.

Per (WFS, plane) everything composes into one affine map from the lenslet frame to the
DM frame, :func:`lenslet_to_plane`: ``F⁻¹ ∘ cone ∘ R(ρ)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from morfeo_calib.optics.affine import symmetric_stretch
from morfeo_calib.optics.footprint import cone_compression
from morfeo_calib.sensors.lenslets import LensletGrid

Matrix2 = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class AffineMap:
    """``q = A p + b`` for points ``p`` (…, 2) as (x, y) [m]."""

    matrix: Matrix2 = ((1.0, 0.0), (0.0, 1.0))
    offset: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_arrays(cls, a: np.ndarray, b: np.ndarray | tuple[float, float]) -> AffineMap:
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        return cls(
            ((float(a[0, 0]), float(a[0, 1])), (float(a[1, 0]), float(a[1, 1]))),
            (float(b[0]), float(b[1])),
        )

    @property
    def a(self) -> np.ndarray:
        """The 2×2 linear part."""
        return np.asarray(self.matrix, dtype=float)

    @property
    def b(self) -> np.ndarray:
        """The translation (2,) [m]."""
        return np.asarray(self.offset, dtype=float)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Map points (…, 2) → (…, 2)."""
        p = np.asarray(points, dtype=float)
        return p @ self.a.T + self.b

    def linear(self, vectors: np.ndarray) -> np.ndarray:
        """Map displacement vectors (…, 2) (linear part only)."""
        return np.asarray(vectors, dtype=float) @ self.a.T

    def compose(self, inner: AffineMap) -> AffineMap:
        """``self ∘ inner``: apply ``inner`` first."""
        return AffineMap.from_arrays(self.a @ inner.a, self.a @ inner.b + self.b)

    def inverse(self) -> AffineMap:
        ai = np.linalg.inv(self.a)
        return AffineMap.from_arrays(ai, -ai @ self.b)

    def as_dict(self) -> dict:
        """JSON-able form (matrix rows, offset [m])."""
        return {"matrix": [list(r) for r in self.matrix], "offset": list(self.offset)}


def rotation_matrix(angle: float) -> np.ndarray:
    """Rotation by ``angle`` [rad] from +x towards +y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Misregistration:
    """Apparent displacement of a DM (or layer) as seen by one WFS (see module docstring).

    ``shift_x_m``, ``shift_y_m``: translation in the DM plane [m]; ``rotation_rad`` [rad];
    ``magnification``: radial, the DM appears scaled by ``1 + magnification``;
    ``anamorphosis_0``/``anamorphosis_45``: differential stretch along x/y and along the
    ±45° diagonals (dimensionless, added to / subtracted from ``1 + magnification``).
    """

    shift_x_m: float = 0.0
    shift_y_m: float = 0.0
    rotation_rad: float = 0.0
    magnification: float = 0.0
    anamorphosis_0: float = 0.0
    anamorphosis_45: float = 0.0

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def with_(self, **changes: float) -> Misregistration:
        return replace(self, **changes)

    @property
    def is_identity(self) -> bool:
        return all(getattr(self, n) == 0.0 for n in self.parameter_names())

    def stretch(self) -> np.ndarray:
        """The symmetric part ``S`` (2×2)."""
        return symmetric_stretch(self.magnification, self.anamorphosis_0, self.anamorphosis_45)

    def dm_to_beam(self) -> AffineMap:
        """``F``: DM-plane coordinates → where they appear in the WFS beam (beam frame)."""
        return AffineMap.from_arrays(
            rotation_matrix(self.rotation_rad) @ self.stretch(), (self.shift_x_m, self.shift_y_m)
        )

    def beam_to_dm(self) -> AffineMap:
        """``F⁻¹``: WFS-footprint (beam) coordinates → DM-plane coordinates."""
        return self.dm_to_beam().inverse()


def pupil_to_plane(
    theta_x: float, theta_y: float, source_range: float, distance: float
) -> AffineMap:
    """Cone map pupil → beam frame of the plane at ``distance`` [m]: ``k p + θ h``.

    ``k = 1 − h/H`` (:func:`~morfeo_calib.optics.footprint.cone_compression`), ``θ`` [rad].
    """
    k = cone_compression(distance, source_range)
    return AffineMap(((k, 0.0), (0.0, k)), (theta_x * distance, theta_y * distance))


def lenslet_to_pupil(grid: LensletGrid) -> AffineMap:
    """Lenslet frame → pupil frame of ``grid`` (its :meth:`LensletGrid.to_pupil` as an
    affine map: lenslet rotation and the registration of the pupil image,
    :class:`~morfeo_calib.sensors.lenslets.PupilImage`)."""
    if not grid.pupil_image.is_identity:
        a, b = grid.pupil_matrix()
        return AffineMap.from_arrays(a, b)
    x, y = grid.to_pupil(np.array([1.0, 0.0]), np.array([0.0, 1.0]))  # images of e_u, e_v
    return AffineMap.from_arrays(np.array([[x[0], x[1]], [y[0], y[1]]]), (0.0, 0.0))


def lenslet_to_plane(
    grid: LensletGrid,
    theta_x: float,
    theta_y: float,
    source_range: float,
    distance: float,
    misregistration: Misregistration | None = None,
) -> AffineMap:
    """One map lenslet frame → DM (plane) frame: ``F⁻¹ ∘ cone ∘ R(ρ)``."""
    m = pupil_to_plane(theta_x, theta_y, source_range, distance).compose(lenslet_to_pupil(grid))
    if misregistration is not None and not misregistration.is_identity:
        m = misregistration.beam_to_dm().compose(m)
    return m
