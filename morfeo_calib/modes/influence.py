"""Actuator influence functions: analytic Gaussian and sampled maps from HDF5 files.

An influence function (IF) ``g_a(q)`` is the OPD [m] at DM-plane point ``q`` [m] for a
command of 1 m on actuator ``a``; actuator positions are (n, 2) arrays of (x, y) [m] in
the DM frame (x along array axis 1, y along axis 0). Every IF here is a function of the
displacement ``q − position_a`` only.

Gaussian (``InfluenceFunction(kind="gaussian")``):
``g(d) = exp(−α |d|²)``, ``α = ln(1/c) / p²``, so that the value at one pitch ``p`` is the
mechanical coupling ``c``; equivalently a Gaussian of standard deviation
``σ = p / √(2 ln(1/c))``. Its integral along a straight segment is an erf expression
(:meth:`GaussianInfluence.segment_integrals`), which makes the geometric Shack-Hartmann
response exact (:mod:`morfeo_calib.interaction.shack_hartmann`).

Sampled maps (``InfluenceFunction(kind="file", path=…)``), HDF5 layout::

    /positions   float64 (n_act, 2)      attrs units="m", dims="actuator,xy"
    /influence   float64 (ny, nx)        one map shared by every actuator, or
                 float64 (n_act, ny, nx) one map per actuator
                                         attrs units="m/m" (OPD per unit command),
                                         dims="[actuator,]y,x"
    root attrs   pixel_m (float, sample spacing [m]),
                 conventions (str, informative)

Sample ``[k, l]`` of a map is the IF at displacement
``((l − (nx−1)/2)·pixel_m, (k − (ny−1)/2)·pixel_m)`` from the actuator: the map is
centred on its actuator, rows along y. Between samples the IF is the cubic B-spline
interpolant; outside the map it is 0, so a map must reach ~0 at its border. Segment
integrals of sampled IFs use composite Gauss–Legendre quadrature of the interpolant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
from scipy import sparse
from scipy.ndimage import map_coordinates, spline_filter
from scipy.spatial import cKDTree
from scipy.special import erf, erfc

from morfeo_calib.config.models import InfluenceFunction

#: Default relative threshold below which an IF value is treated as 0 (pair cut-off).
DEFAULT_TOL = 1e-10


def erf_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``erf(b) − erf(a)`` without cancellation when both arguments share a sign."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = erf(b) - erf(a)
    pos = (a > 0) & (b > 0)
    neg = (a < 0) & (b < 0)
    out[pos] = erfc(a[pos]) - erfc(b[pos])
    out[neg] = erfc(-b[neg]) - erfc(-a[neg])
    return out


@dataclass(frozen=True)
class GaussianInfluence:
    """Gaussian IF of coupling ``coupling`` at one ``pitch`` [m]: ``exp(−ln(1/c) d²/p²)``."""

    pitch: float
    coupling: float = 0.3

    def __post_init__(self) -> None:
        if not (0.0 < self.coupling < 1.0) or self.pitch <= 0:
            raise ValueError("need pitch > 0 and 0 < coupling < 1")

    @property
    def alpha(self) -> float:
        """``ln(1/c) / p²`` [1/m²]."""
        return math.log(1.0 / self.coupling) / self.pitch**2

    @property
    def sigma(self) -> float:
        """Standard deviation [m]: ``g = exp(−d²/(2σ²))``."""
        return 1.0 / math.sqrt(2.0 * self.alpha)

    def support_radius(self, tol: float = DEFAULT_TOL) -> float:
        """Distance [m] beyond which ``g < tol``."""
        return math.sqrt(math.log(1.0 / tol) / self.alpha)

    def values(self, d: np.ndarray, actuator: np.ndarray | None = None) -> np.ndarray:
        """``g(d)`` at displacements ``d`` (…, 2) [m] (``actuator`` unused: shift-invariant)."""
        d = np.asarray(d, dtype=float)
        r2 = d[..., 0] * d[..., 0]
        r2 += d[..., 1] * d[..., 1]
        return np.exp(-self.alpha * r2)

    def segment_integrals(
        self, w: np.ndarray, e: np.ndarray, actuator: np.ndarray | None = None
    ) -> np.ndarray:
        """``∫_0^1 g(w + t e) dt`` for segments starting at displacement ``w`` (n, 2), vector ``e``.

        Closed form: with ``E = |e|²``, ``b = w·e``, the perpendicular distance
        ``d⊥² = |w|² − b²/E`` and ``β = √(α E)``,
        ``∫ = exp(−α d⊥²) · √π / (2β) · [erf(β (1 + b/E)) − erf(β b/E)]``.
        """
        w = np.asarray(w, dtype=float)
        e = np.asarray(e, dtype=float)
        a = self.alpha
        ee = np.einsum("...i,...i->...", e, e)
        b = np.einsum("...i,...i->...", w, e)
        ww = np.einsum("...i,...i->...", w, w)
        t0 = b / ee
        dperp2 = np.maximum(ww - b * t0, 0.0)
        beta = np.sqrt(a * ee)
        return (
            np.exp(-a * dperp2)
            * (0.5 * math.sqrt(math.pi) / beta)
            * erf_difference(beta * t0, beta * (1.0 + t0))
        )


@dataclass(frozen=True, eq=False)
class SampledInfluence:
    """IFs sampled on a grid of spacing ``pixel_m`` centred on each actuator (module docs).

    ``maps`` is (ny, nx) (shared) or (n_act, ny, nx); values in metres of OPD per metre of
    command. Interpolation: cubic B-spline, 0 outside the map.
    """

    pixel_m: float
    maps: np.ndarray
    _coeffs: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = np.asarray(self.maps, dtype=float)
        if m.ndim == 2:
            m = m[None]
        if m.ndim != 3 or min(m.shape[1:]) < 4:
            raise ValueError("maps must be (ny, nx) or (n_act, ny, nx) with ny, nx ≥ 4")
        if self.pixel_m <= 0:
            raise ValueError("pixel_m must be positive")
        # Zero padding (the IF is 0 outside its map), then B-spline coefficients per map.
        padded = np.pad(m, ((0, 0), (3, 3), (3, 3)))
        coeffs = np.stack([spline_filter(p, order=3, mode="grid-constant") for p in padded])
        object.__setattr__(self, "maps", m)
        object.__setattr__(self, "_coeffs", coeffs)

    @property
    def shared(self) -> bool:
        return self.maps.shape[0] == 1

    def support_radius(self, tol: float = DEFAULT_TOL) -> float:
        """Half-diagonal of the map [m] (+2 pixels of spline support)."""
        ny, nx = self.maps.shape[1:]
        return 0.5 * math.hypot(nx + 3, ny + 3) * self.pixel_m

    def values(self, d: np.ndarray, actuator: np.ndarray | None = None) -> np.ndarray:
        """IF at displacements ``d`` (…, 2) [m] from actuator(s) ``actuator`` (same shape …)."""
        d = np.asarray(d, dtype=float)
        shape = d.shape[:-1]
        d = d.reshape(-1, 2)
        ny, nx = self.maps.shape[1:]
        cols = d[:, 0] / self.pixel_m + 0.5 * (nx - 1) + 3.0
        rows = d[:, 1] / self.pixel_m + 0.5 * (ny - 1) + 3.0
        out = np.zeros(len(d))
        groups: list[tuple[int, slice | np.ndarray]]
        if self.shared:
            groups = [(0, slice(None))]
        else:
            if actuator is None:
                raise ValueError("per-actuator maps need the actuator index of each point")
            act = np.broadcast_to(np.asarray(actuator), shape).reshape(-1)
            order = np.argsort(act, kind="stable")
            uniq, starts = np.unique(act[order], return_index=True)
            bounds = np.append(starts, len(order))
            groups = [(int(u), order[bounds[i] : bounds[i + 1]]) for i, u in enumerate(uniq)]
        for k, sel in groups:
            out[sel] = map_coordinates(
                self._coeffs[k],
                [rows[sel], cols[sel]],
                order=3,
                prefilter=False,
                mode="grid-constant",
                cval=0.0,
            )
        return out.reshape(shape)

    def segment_integrals(
        self, w: np.ndarray, e: np.ndarray, actuator: np.ndarray | None = None
    ) -> np.ndarray:
        """``∫_0^1 g(w + t e) dt`` by composite Gauss–Legendre (4 nodes per pixel length)."""
        w = np.asarray(w, dtype=float).reshape(-1, 2)
        e = np.asarray(e, dtype=float).reshape(-1, 2)
        if len(w) == 0:
            return np.zeros(0)
        length = float(np.max(np.hypot(e[:, 0], e[:, 1])))
        n_panels = max(2, math.ceil(length / self.pixel_m))
        xg, wg = np.polynomial.legendre.leggauss(4)
        t = ((np.arange(n_panels)[:, None] + 0.5 * (xg[None, :] + 1.0)) / n_panels).ravel()
        wt = np.tile(wg / (2.0 * n_panels), n_panels)
        pts = w[:, None, :] + t[None, :, None] * e[:, None, :]
        act = None if actuator is None else np.repeat(np.asarray(actuator), len(t))
        vals = self.values(pts.reshape(-1, 2), act).reshape(len(w), len(t))
        return vals @ wt


Influence = GaussianInfluence | SampledInfluence


# ----------------------------------------------------------------------------- files


def save_influence_hdf5(
    path: str | Path, positions: np.ndarray, maps: np.ndarray, pixel_m: float
) -> None:
    """Write IFs in the layout of the module docstring."""
    positions = np.asarray(positions, dtype=float)
    maps = np.asarray(maps, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError("positions must be (n_act, 2)")
    if maps.ndim == 3 and maps.shape[0] != len(positions):
        raise ValueError("per-actuator maps need one map per position")
    with h5py.File(path, "w") as f:
        f.attrs["pixel_m"] = float(pixel_m)
        f.attrs["conventions"] = (
            "map[k, l] = IF at ((l-(nx-1)/2)*pixel_m, (k-(ny-1)/2)*pixel_m) from its actuator; "
            "x along array axis 1, y along axis 0; OPD [m] per command [m]"
        )
        d = f.create_dataset("positions", data=positions)
        d.attrs["units"] = "m"
        d.attrs["dims"] = "actuator,xy"
        d = f.create_dataset("influence", data=maps)
        d.attrs["units"] = "m/m"
        d.attrs["dims"] = "actuator,y,x" if maps.ndim == 3 else "y,x"


def load_influence_hdf5(path: str | Path) -> tuple[np.ndarray, SampledInfluence]:
    """Read ``(positions (n, 2) [m], SampledInfluence)`` from an HDF5 IF file."""
    with h5py.File(path, "r") as f:
        for name in ("positions", "influence"):
            if name not in f:
                raise ValueError(f"{path}: missing dataset '/{name}'")
        if "pixel_m" not in f.attrs:
            raise ValueError(f"{path}: missing root attribute 'pixel_m'")
        positions = np.asarray(f["positions"][...], dtype=float)
        maps = np.asarray(f["influence"][...], dtype=float)
        pixel = float(f.attrs["pixel_m"])
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"{path}: /positions must be (n_act, 2), got {positions.shape}")
    if maps.ndim == 3 and maps.shape[0] != len(positions):
        raise ValueError(f"{path}: {maps.shape[0]} maps for {len(positions)} actuators")
    return positions, SampledInfluence(pixel, maps)


def make_influence(spec: InfluenceFunction, pitch: float) -> tuple[np.ndarray | None, Influence]:
    """IF model of a config entry: ``(positions from the file or None, influence)``."""
    if spec.kind == "gaussian":
        return None, GaussianInfluence(pitch, spec.coupling)
    assert spec.path is not None  # the model's validator: kind 'file' needs a path
    return load_influence_hdf5(spec.path)


# ----------------------------------------------------------------------------- sampling


def influence_matrix(
    positions: np.ndarray,
    influence: Influence,
    points: np.ndarray,
    tol: float = DEFAULT_TOL,
) -> sparse.csr_matrix:
    """Sparse (n_points × n_act) matrix of ``g_a(point)`` [m/m], pairs within the IF support."""
    positions = np.asarray(positions, dtype=float)
    points = np.asarray(points, dtype=float)
    pairs = cKDTree(points).sparse_distance_matrix(
        cKDTree(positions), influence.support_radius(tol), output_type="ndarray"
    )
    rows, cols = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    vals = influence.values(points[rows] - positions[cols], cols)
    keep = np.abs(vals) > tol
    return sparse.csr_matrix(
        (vals[keep], (rows[keep], cols[keep])), shape=(len(points), len(positions))
    )
