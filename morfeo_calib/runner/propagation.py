"""Geometric propagation for the reference runner: layers and DMs seen from a source.

A source in direction θ = (θx, θy) [rad] at range H [m] (``inf`` for natural guide stars
and science directions) sees, from pupil point x_p, the plane at distance h along the
line of sight at ``x = x_p·(1 − h/H) + θ·h`` (the cone of an LGS compresses the footprint
by 1 − h/H; :func:`morfeo_calib.optics.footprint.cone_compression`). The OPD a source
sees is the sum over planes of each plane's OPD at those points: layer screens
(:mod:`morfeo_calib.runner.phase_screens`) sampled by bilinear interpolation
(:mod:`morfeo_calib.runner.grid`), and DM surfaces.

DMs (:class:`GaussianDM`): the surface is ``Σ_a c_a · exp(ln(c)·|p − p_a|²/pitch²)`` [m
of OPD per m of command] with actuators at ``config.derived.dm_actuator_positions`` and
coupling c (value at one pitch), evaluated exactly (no truncation) at the points ``p`` of
the DM's own frame. The DM's *true* placement is an affine map from its own frame to the
plane it is seen in, ``q = A·p + s`` (:class:`Misregistration`: shift s in the DM plane,
rotation, radial magnification, two anamorphosis terms); a point q of the plane reads the
surface at ``p = A⁻¹(q − s)``. So a DM shifted by s shows at q what the nominal DM shows
at q − s. This transform is the runner's own, independent of ``optics/`` and
``misregistration/``: it is the simulated truth the products are validated against.

The DM OPD *adds* to the atmospheric OPD: residual = atmosphere + Σ DM surfaces, so a
command that cancels the turbulence is the negative of its OPD (interaction matrices
measure slopes per unit of +command, hence a loop that integrates −g·Mc·s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import DeformableMirror, SystemConfig
from morfeo_calib.optics.footprint import cone_compression
from morfeo_calib.runner.grid import Grid2D, bounding_grid


def pupil_to_plane(
    x: np.ndarray,
    y: np.ndarray,
    theta_x: float,
    theta_y: float,
    source_range_m: float,
    distance_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Points [m] on the plane at ``distance_m`` seen from pupil points (x, y) [m]."""
    k = cone_compression(distance_m, source_range_m)
    return (
        np.asarray(x, dtype=float) * k + theta_x * distance_m,
        np.asarray(y, dtype=float) * k + theta_y * distance_m,
    )


# ------------------------------------------------------------------ misregistration


@dataclass(frozen=True)
class AffineMap:
    """``q = matrix·p + shift`` on (x, y) points [m]."""

    matrix: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    shift: tuple[float, float] = (0.0, 0.0)

    def _m(self) -> np.ndarray:
        return np.asarray(self.matrix, dtype=float)

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = self._m()
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return (
            m[0, 0] * x + m[0, 1] * y + self.shift[0],
            m[1, 0] * x + m[1, 1] * y + self.shift[1],
        )

    def inverse_apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points p with ``apply(p) = (x, y)``."""
        mi = np.linalg.inv(self._m())
        u = np.asarray(x, dtype=float) - self.shift[0]
        v = np.asarray(y, dtype=float) - self.shift[1]
        return mi[0, 0] * u + mi[0, 1] * v, mi[1, 0] * u + mi[1, 1] * v

    def then(self, other: AffineMap) -> AffineMap:
        """The map ``other ∘ self`` (apply self first)."""
        a, b = self._m(), other._m()
        m = b @ a
        s = b @ np.asarray(self.shift) + np.asarray(other.shift)
        return AffineMap(
            ((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1]))),
            (float(s[0]), float(s[1])),
        )

    @property
    def is_identity(self) -> bool:
        return np.allclose(self._m(), np.eye(2), rtol=0, atol=1e-15) and not any(self.shift)


@dataclass(frozen=True)
class Misregistration:
    """True placement of a DM as seen in its conjugate plane (DESIGN.md conventions).

    The DM frame maps to the plane by ``q = R(rotation)·S·p + (shift_x, shift_y)`` with
    ``S = [[1 + magnification + anamorphosis_0, anamorphosis_45],
    [anamorphosis_45, 1 + magnification − anamorphosis_0]]``: ``magnification`` is the
    relative radial scale change (0 = none), ``anamorphosis_0`` stretches x against y,
    ``anamorphosis_45`` the diagonals; rotation [rad] is positive from +x towards +y;
    shifts are metres in the DM plane.
    """

    shift_x_m: float = 0.0
    shift_y_m: float = 0.0
    rotation_rad: float = 0.0
    magnification: float = 0.0
    anamorphosis_0: float = 0.0
    anamorphosis_45: float = 0.0

    def affine(self) -> AffineMap:
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        a = np.array(
            [
                [1.0 + self.magnification + self.anamorphosis_0, self.anamorphosis_45],
                [self.anamorphosis_45, 1.0 + self.magnification - self.anamorphosis_0],
            ]
        )
        m = np.array([[c, -s], [s, c]]) @ a
        return AffineMap(
            ((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1]))),
            (self.shift_x_m, self.shift_y_m),
        )


# ------------------------------------------------------------------ DMs


class GaussianDM:
    """A DM with Gaussian influence functions on its actuator lattice (module docstring).

    ``positions`` (n_act, 2) [m] are the actuator centres in the DM's own frame; they
    must lie on the square lattice ``k·pitch`` (as ``dm_actuator_positions`` makes them),
    which :meth:`grid_factors` uses to evaluate the surface on a grid as two small
    matrix products (a Gaussian on a square lattice is separable in x and y).
    """

    def __init__(
        self,
        name: str,
        distance_m: float,
        pitch_m: float,
        coupling: float,
        positions: np.ndarray,
        placement: AffineMap | None = None,
    ) -> None:
        if not 0.0 < coupling < 1.0:
            raise ValueError("coupling must lie in (0, 1)")
        self.name = name
        self.distance_m = float(distance_m)
        self.pitch_m = float(pitch_m)
        self.coupling = float(coupling)
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        self.placement = placement or AffineMap()
        self._k = math.log(coupling) / pitch_m**2  # exp(k r²)
        lat = self.positions / pitch_m
        ij = np.round(lat).astype(np.int64)
        if not np.allclose(lat, ij, rtol=0, atol=1e-6):
            raise ValueError(f"{name}: actuators are not on the lattice k·pitch")
        self._lattice_x = np.arange(ij[:, 0].min(), ij[:, 0].max() + 1) * pitch_m
        self._lattice_y = np.arange(ij[:, 1].min(), ij[:, 1].max() + 1) * pitch_m
        self._col = ij[:, 0] - ij[:, 0].min()
        self._row = ij[:, 1] - ij[:, 1].min()

    @property
    def n_actuators(self) -> int:
        return len(self.positions)

    def with_placement(self, placement: AffineMap) -> GaussianDM:
        return GaussianDM(
            self.name, self.distance_m, self.pitch_m, self.coupling, self.positions, placement
        )

    def to_dm_frame(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """DM-frame points read by plane points (x, y) [m]."""
        return self.placement.inverse_apply(x, y)

    def influence(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Dense (n_points, n_actuators) influence matrix at plane points (x, y) [m]."""
        px, py = self.to_dm_frame(np.ravel(x), np.ravel(y))
        dx = px[:, None] - self.positions[None, :, 0]
        dy = py[:, None] - self.positions[None, :, 1]
        return np.exp(self._k * (dx * dx + dy * dy))

    def surface(self, x: np.ndarray, y: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Surface OPD [m] at plane points (x, y) [m] for actuator ``commands`` [m]."""
        c = np.asarray(commands, dtype=float)
        out = np.empty(np.size(x))
        step = 4096
        xf, yf = np.ravel(x), np.ravel(y)
        for s in range(0, xf.size, step):
            out[s : s + step] = self.influence(xf[s : s + step], yf[s : s + step]) @ c
        return out.reshape(np.shape(x))

    def lattice(self, commands: np.ndarray) -> np.ndarray:
        """Commands scattered on the full lattice (n_lat_y, n_lat_x), zero where no actuator."""
        out = np.zeros((self._lattice_y.size, self._lattice_x.size))
        out[self._row, self._col] = commands
        return out

    def grid_factors(self, grid: Grid2D) -> tuple[np.ndarray, np.ndarray]:
        """(Ey, Ex) such that the surface on the DM-frame ``grid`` is ``Ey · L · Exᵀ``.

        L is :meth:`lattice` of the commands; Ey is (ny, n_lat_y), Ex is (nx, n_lat_x).
        """
        ex = np.exp(self._k * (grid.x()[:, None] - self._lattice_x[None, :]) ** 2)
        ey = np.exp(self._k * (grid.y()[:, None] - self._lattice_y[None, :]) ** 2)
        return ey, ex


def config_dms(
    cfg: SystemConfig, misregistration: dict[str, Misregistration] | None = None
) -> list[GaussianDM]:
    """The configuration's DMs (Gaussian influence functions) with their true placement."""
    mis = misregistration or {}
    unknown = set(mis) - {d.name for d in cfg.dms}
    if unknown:
        raise ValueError(f"misregistration for unknown DM(s): {sorted(unknown)}")
    out = []
    for dm in cfg.dms:
        out.append(_gaussian_dm(cfg, dm, mis.get(dm.name)))
    return out


def _gaussian_dm(
    cfg: SystemConfig, dm: DeformableMirror, mis: Misregistration | None
) -> GaussianDM:
    if dm.influence.kind != "gaussian":
        raise ValueError(f"{dm.name}: the runner models Gaussian influence functions only")
    return GaussianDM(
        dm.name,
        dm.conjugation_m,
        dm.pitch_m,
        dm.influence.coupling,
        derived.dm_actuator_positions(cfg, dm),
        mis.affine() if mis is not None else None,
    )


class DMGridSampler:
    """A DM surface on a DM-frame grid, then bilinear onto many plane points.

    For many points (science directions) this is far cheaper than the dense influence
    matrix: the grid surface costs two small products (:meth:`GaussianDM.grid_factors`)
    and the sampling one sparse mat-vec. The grid pixel is ``min(max_pixel_m,
    pitch/32)``; the bilinear error is about ``δ²/8 · (|∂²S/∂x²| + |∂²S/∂y²|)``, for
    one influence function (curvature 2 ln(1/c)/pitch² at its peak, c = 0.3) 6e-4 of
    its stroke at δ = pitch/32.
    """

    def __init__(self, dm: GaussianDM, x: np.ndarray, y: np.ndarray, max_pixel_m: float) -> None:
        self.dm = dm
        px, py = dm.to_dm_frame(np.ravel(x), np.ravel(y))
        self.grid = bounding_grid(px, py, min(max_pixel_m, dm.pitch_m / 32.0), margin=1)
        self.sampling = self.grid.bilinear(px, py)
        self._ey, self._ex = dm.grid_factors(self.grid)

    def grid_surface(self, commands: np.ndarray) -> np.ndarray:
        lat = self.dm.lattice(commands)
        # Two einsum contractions (numpy's own loops), not BLAS: threaded OpenBLAS is
        # ~20× slower on these thin products on a loaded 2-core machine.
        return np.einsum("ia,aj->ij", self._ey, np.einsum("ab,jb->aj", lat, self._ex))

    def sample(self, commands: np.ndarray) -> np.ndarray:
        """Surface OPD [m] at the sampler's points, flattened."""
        return self.sampling @ self.grid_surface(commands).ravel()
