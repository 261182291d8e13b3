"""The axes of the NCPA look-up table and its interpolation (pure functions).

Axes, in this order: elevation [deg] (increasing nodes), derotation angle [deg]
(uniform nodes ``0, step, …, 360 − step``, **periodic**: 360° is 0°), sodium mean
altitude [m] (increasing nodes). A table holds one vector per node, shape
``(n_el, n_rot, n_na, n_values)``.

Interpolation: multilinear (trilinear), with the derotation axis wrapped (the cell
between the last node and 360° joins the first node). Outside the elevation or sodium
nodes a value is refused unless it lies within the axis margin, where the edge node is
used (constant extrapolation; reported as ``clamped``) — never a silent extrapolation.
A condition that is not physical is refused whatever the margin: an elevation outside
(0°, 90°] (91.5° is not "90° plus a margin"), a sodium altitude that is not positive.

Error estimate of linear interpolation: on a cell of width ``h`` the error of a
function with second derivative ``f''`` is at most ``h²/8·|f''|``; ``h²·f''`` is
estimated at each node by the second difference ``f(i−1) − 2 f(i) + f(i+1)`` along each
axis (periodic on the derotation axis, one-sided ends taken from the neighbouring
interior node). :func:`interpolation_error` returns, per node, the root-sum-square over
the three axes of ``|Δ²f|/8`` (norm over the values) — the bound of the largest error in
the cells around that node, second-order accurate for a smooth table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.errors import MorfeoError


class AxisOutOfRange(MorfeoError):
    """A requested condition lies outside the table beyond the axis margin (exit 2)."""


@dataclass(frozen=True, eq=False)
class LUTAxes:
    """Nodes and margins: elevations [deg], derotations [deg], sodium altitudes [m]."""

    elevation_deg: np.ndarray
    derotation_deg: np.ndarray
    sodium_altitude_m: np.ndarray
    elevation_margin_deg: float = 0.0
    sodium_margin_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("elevation_deg", "derotation_deg", "sodium_altitude_m"):
            v = np.asarray(getattr(self, name), dtype=float).ravel()
            if v.size < 1 or not np.all(np.isfinite(v)):
                raise ValueError(f"axis {name}: needs finite nodes")
            if v.size > 1 and np.any(np.diff(v) <= 0):
                raise ValueError(f"axis {name}: nodes must increase strictly")
            object.__setattr__(self, name, v)
        rot = self.derotation_deg
        step = 360.0 / rot.size
        if not np.allclose(rot, np.arange(rot.size) * step, atol=1e-9):
            raise ValueError("derotation nodes must be 0, step, …, 360 − step")

    @classmethod
    def from_config(cls, ncpa) -> LUTAxes:
        n = int(round(360.0 / ncpa.derotation_step_deg))
        return cls(
            np.asarray(ncpa.elevation_nodes_deg, dtype=float),
            np.arange(n) * (360.0 / n),
            np.asarray(ncpa.sodium_altitude_nodes_m, dtype=float),
            float(ncpa.elevation_margin_deg),
            float(ncpa.sodium_margin_m),
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.elevation_deg.size, self.derotation_deg.size, self.sodium_altitude_m.size)

    def nodes(self) -> np.ndarray:
        """Every node as (elevation, derotation, sodium), shape (n_el, n_rot, n_na, 3)."""
        e, r, h = np.meshgrid(
            self.elevation_deg, self.derotation_deg, self.sodium_altitude_m, indexing="ij"
        )
        return np.stack([e, r, h], axis=-1)

    def nearest(self, elevation_deg: float, derotation_deg: float, sodium_m: float):
        """Index (i, j, k) of the node nearest to a condition (periodic in derotation)."""
        i = int(np.argmin(np.abs(self.elevation_deg - elevation_deg)))
        step = 360.0 / self.derotation_deg.size
        j = int(round((derotation_deg % 360.0) / step)) % self.derotation_deg.size
        k = int(np.argmin(np.abs(self.sodium_altitude_m - sodium_m)))
        return i, j, k

    def inside(self, elevation_deg: float, sodium_m: float) -> bool:
        """Whether a condition is within the table plus its margins."""
        try:
            _physical(elevation_deg, sodium_m)
            _bounded(self.elevation_deg, elevation_deg, self.elevation_margin_deg, "e", "")
            _bounded(self.sodium_altitude_m, sodium_m, self.sodium_margin_m, "s", "")
        except AxisOutOfRange:
            return False
        return True


def _physical(elevation_deg: float, sodium_m: float) -> None:
    """Refuse a condition that is not physical, whatever the table's margins."""
    if not (math.isfinite(elevation_deg) and 0.0 < elevation_deg <= 90.0):
        raise AxisOutOfRange(f"elevation {elevation_deg:g}° is not a finite elevation in (0°, 90°]")
    if not (math.isfinite(sodium_m) and sodium_m > 0.0):
        raise AxisOutOfRange(f"sodium altitude {sodium_m:g} m is not a finite positive altitude")


def _bounded(nodes: np.ndarray, x: float, margin: float, name: str, unit: str):
    """(lower index, weight of the upper node, clamped?) on a bounded axis."""
    if not math.isfinite(x):
        raise AxisOutOfRange(f"{name} must be finite (got {x!r})")
    lo, hi = float(nodes[0]), float(nodes[-1])
    if x < lo - margin - 1e-9 or x > hi + margin + 1e-9:
        raise AxisOutOfRange(
            f"{name} {x:g}{unit} is outside the table [{lo:g}, {hi:g}]{unit} by more than "
            f"its margin {margin:g}{unit}: no extrapolation"
        )
    clamped = x < lo or x > hi
    xc = min(max(x, lo), hi)
    if nodes.size == 1:
        return 0, 0.0, clamped
    i = int(np.clip(np.searchsorted(nodes, xc, side="right") - 1, 0, nodes.size - 2))
    w = (xc - nodes[i]) / (nodes[i + 1] - nodes[i])
    return i, float(w), clamped


def _periodic(n: int, x: float):
    if not math.isfinite(x):
        raise AxisOutOfRange(f"derotation must be finite (got {x!r})")
    step = 360.0 / n
    u = (x % 360.0) / step
    i = int(math.floor(u)) % n
    return i, (i + 1) % n, float(u - math.floor(u))


@dataclass(frozen=True)
class Weights:
    """The (up to 8) nodes a condition interpolates from, their weights, and clamping."""

    nodes: tuple[tuple[int, int, int], ...]
    weights: tuple[float, ...]
    clamped: tuple[str, ...]


def weights(axes: LUTAxes, elevation_deg: float, derotation_deg: float, sodium_m: float) -> Weights:
    """Trilinear weights of a condition (module docstring); raises :class:`AxisOutOfRange`."""
    _physical(elevation_deg, sodium_m)
    i, wi, ci = _bounded(
        axes.elevation_deg, float(elevation_deg), axes.elevation_margin_deg, "elevation", "°"
    )
    k, wk, ck = _bounded(
        axes.sodium_altitude_m, float(sodium_m), axes.sodium_margin_m, "sodium altitude", " m"
    )
    j0, j1, wj = _periodic(axes.derotation_deg.size, float(derotation_deg))
    ni, nk = axes.elevation_deg.size, axes.sodium_altitude_m.size
    acc: dict[tuple[int, int, int], float] = {}
    for ii, fi in ((i, 1 - wi), (min(i + 1, ni - 1), wi)):
        for jj, fj in ((j0, 1 - wj), (j1, wj)):
            for kk, fk in ((k, 1 - wk), (min(k + 1, nk - 1), wk)):
                f = fi * fj * fk
                if f != 0.0:
                    acc[(ii, jj, kk)] = acc.get((ii, jj, kk), 0.0) + f
    clamped = tuple(n for n, c in (("elevation", ci), ("sodium_altitude", ck)) if c)
    return Weights(tuple(acc), tuple(acc.values()), clamped)


def interpolate(table: np.ndarray, w: Weights) -> np.ndarray:
    """``Σ w_n · table[n]`` over the nodes of ``w`` (table shape (n_el, n_rot, n_na, …))."""
    out = np.zeros(table.shape[3:], dtype=float)
    for n, f in zip(w.nodes, w.weights, strict=True):
        out += f * table[n]
    return out


def _second_difference(t: np.ndarray, axis: int, periodic: bool) -> np.ndarray:
    n = t.shape[axis]
    if periodic:
        return np.roll(t, 1, axis) - 2 * t + np.roll(t, -1, axis)
    if n < 3:
        return np.zeros_like(t)
    d = np.zeros_like(t)
    inner = [slice(None)] * t.ndim
    inner[axis] = slice(1, n - 1)
    a = [slice(None)] * t.ndim
    a[axis] = slice(0, n - 2)
    c = [slice(None)] * t.ndim
    c[axis] = slice(2, n)
    d[tuple(inner)] = t[tuple(a)] - 2 * t[tuple(inner)] + t[tuple(c)]
    first = [slice(None)] * t.ndim
    first[axis] = slice(0, 1)
    second = [slice(None)] * t.ndim
    second[axis] = slice(1, 2)
    last = [slice(None)] * t.ndim
    last[axis] = slice(n - 1, n)
    before = [slice(None)] * t.ndim
    before[axis] = slice(n - 2, n - 1)
    d[tuple(first)] = d[tuple(second)]
    d[tuple(last)] = d[tuple(before)]
    return d


def interpolation_error(table: np.ndarray) -> np.ndarray:
    """Per node, the estimated bound of the linear-interpolation error in the cells around
    it (module docstring), as the norm over the trailing value axis: (n_el, n_rot, n_na)."""
    t = np.asarray(table, dtype=float)
    parts = [np.linalg.norm(_second_difference(t, ax, ax == 1), axis=-1) / 8.0 for ax in range(3)]
    return np.sqrt(sum(p**2 for p in parts))
