"""Regular sampling grids of the runner and bilinear interpolation onto scattered points.

A :class:`Grid2D` is a rectangular array of samples, pixel ``pixel`` [m], whose element
``[0, 0]`` sits at ``(x0, y0)``; element ``[i, j]`` is at ``(x0 + j·pixel, y0 + i·pixel)``
(x along array axis 1, y along axis 0, DESIGN.md conventions). Arrays live flattened in
row-major order, so the flat index of ``[i, j]`` is ``i·nx + j``.

Interpolation is bilinear: a point at fractional grid coordinates ``(j + a, i + b)`` takes
``(1−a)(1−b)·g[i, j] + a(1−b)·g[i, j+1] + (1−a)b·g[i+1, j] + ab·g[i+1, j+1]``. It is
exact for functions linear in x and in y (tilts), which the slope tests rely on, and its
weights are assembled once into a sparse matrix so that sampling is one mat-vec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

#: Tolerance, in pixels, for points a rounding error outside the grid.
_EDGE_TOL = 1e-6


@dataclass(frozen=True)
class Grid2D:
    """A regular grid: corner sample ``(x0, y0)`` [m], ``pixel`` [m], ``shape`` (ny, nx)."""

    x0: float
    y0: float
    pixel: float
    shape: tuple[int, int]

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    def x(self) -> np.ndarray:
        return self.x0 + self.pixel * np.arange(self.shape[1])

    def y(self) -> np.ndarray:
        return self.y0 + self.pixel * np.arange(self.shape[0])

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Sample coordinates (xx, yy), each of ``shape``."""
        return np.meshgrid(self.x(), self.y())

    def contains(self, x: np.ndarray, y: np.ndarray) -> bool:
        u = (np.asarray(x) - self.x0) / self.pixel
        v = (np.asarray(y) - self.y0) / self.pixel
        ny, nx = self.shape
        lo, hi_u, hi_v = -_EDGE_TOL, nx - 1 + _EDGE_TOL, ny - 1 + _EDGE_TOL
        return bool(np.all((u >= lo) & (u <= hi_u) & (v >= lo) & (v <= hi_v)))

    def bilinear(self, x: np.ndarray, y: np.ndarray) -> sp.csr_matrix:
        """Sparse (n_points, grid size) bilinear interpolation weights at points (x, y) [m]."""
        return bilinear_matrix(self, x, y)


def bounding_grid(x: np.ndarray, y: np.ndarray, pixel: float, margin: int = 1) -> Grid2D:
    """Smallest grid of ``pixel`` aligned on multiples of ``pixel`` covering the points.

    ``margin`` extra samples are kept on every side. Aligning the corner on the lattice
    ``k·pixel`` makes grids built for different sets of points share their samples.
    """
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size == 0:
        raise ValueError("no points to cover")
    jx0 = math.floor(x.min() / pixel + _EDGE_TOL) - margin
    jx1 = math.ceil(x.max() / pixel - _EDGE_TOL) + margin
    iy0 = math.floor(y.min() / pixel + _EDGE_TOL) - margin
    iy1 = math.ceil(y.max() / pixel - _EDGE_TOL) + margin
    return Grid2D(jx0 * pixel, iy0 * pixel, pixel, (iy1 - iy0 + 1, jx1 - jx0 + 1))


def bilinear_matrix(grid: Grid2D, x: np.ndarray, y: np.ndarray) -> sp.csr_matrix:
    """Sparse (n_points, grid.size) matrix of bilinear weights; every point must be inside."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    ny, nx = grid.shape
    if nx < 2 or ny < 2:
        raise ValueError("bilinear interpolation needs a grid of at least 2 × 2 samples")
    if not grid.contains(x, y):
        raise ValueError("points fall outside the interpolation grid")
    u = np.clip((x - grid.x0) / grid.pixel, 0.0, nx - 1.0)
    v = np.clip((y - grid.y0) / grid.pixel, 0.0, ny - 1.0)
    j = np.minimum(np.floor(u).astype(np.int64), nx - 2)
    i = np.minimum(np.floor(v).astype(np.int64), ny - 2)
    a = u - j
    b = v - i
    base = i * nx + j
    cols = np.stack([base, base + 1, base + nx, base + nx + 1], axis=1)
    w = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)
    rows = np.repeat(np.arange(x.size), 4)
    m = sp.csr_matrix((w.ravel(), (rows, cols.ravel())), shape=(x.size, grid.size))
    m.eliminate_zeros()
    return m
