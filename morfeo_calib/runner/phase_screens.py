"""Von Kármán phase screens with subharmonics, in frozen flow, for the reference runner.

This is the runner's *own* atmosphere: it shares no code with ``atmosphere/`` (the
covariances the reconstructors are built from), so the closed loop checks the matrices
against an independent statistical model.

Statistics (phase in radians at the reference wavelength λ_ref of r0; OPD = φ·λ_ref/2π is
achromatic):

* PSD ``W(f) = c_W · r0^(−5/3) · (f² + 1/L0²)^(−11/6)`` [rad² m²], f in cycles/m, with
  ``c_W = (24/5 · Γ(6/5))^(5/6) · Γ(11/6)² / (2 π^(11/3)) = 0.0228956`` (Kolmogorov's
  "0.023"; Roddier 1981, Prog. Opt. 19; von Kármán form as in Conan 2000, and Schmidt,
  *Numerical Simulation of Optical Wave Propagation*, SPIE 2010, ch. 9).
* Variance ``σ² = Γ(11/6) Γ(5/6) / (2 π^(8/3)) · (24/5 Γ(6/5))^(5/6) · (L0/r0)^(5/3)
  = 0.0863143 (L0/r0)^(5/3)``.
* Structure function (the Fourier–Hankel transform of W, evaluated in closed form):
  ``D(r) = 2σ² · [1 − 2^(1/6)/Γ(5/6) · z^(5/6) K_{5/6}(z)]``, ``z = 2π r/L0``, i.e.
  ``0.172629 (L0/r0)^(5/3) [1 − (2π^(5/6)/Γ(5/6)) (r/L0)^(5/6) K_{5/6}(2π r/L0)]``; for
  r ≪ L0 it tends to Kolmogorov's ``6.8839 (r/r0)^(5/3)``. (The often-quoted 0.17253 is
  0.06 % low; the tests check the closed form against a numerical integral of W.)

Generation (``phase_screen``): the FFT method on an n × n grid of pixel δ — complex
Gaussian coefficients of variance ``2 W(f) Δf²`` (Δf = 1/(nδ)), real part of the inverse
transform — for the lattice frequencies outside the central (2·ring + 1)² block (ring 2
by default). The low frequencies are rebuilt with Lane et al. (1992, Waves Random Media
2, 209) subharmonics: the lattice cells of the central block but its centre, then P
levels (3 by default) of 3 × 3 cells of side Δf/3^p tiling the central cell (each
level's central sub-cell is the next level; the scheme Johansson & Gavel 1994, Proc.
SPIE 2200, 372, revisit for its large-scale deficit). Each of these cells contributes
one term whose complex Gaussian amplitude has the PSD *integrated over the cell* as
variance and whose frequency is drawn inside the cell with density ∝ W (Charnotskii's
sparse-spectrum sampling, JOSA A 30, 479, 2013), so the expected covariance of the
low-frequency part is that of the continuous spectrum. Classic Lane subharmonics (PSD
at the cell centre, fixed frequencies) leave the structure function 10–15 % low at half
the screen for a 5 m screen and L0 = 25 m; this scheme is within ~1.5 % there (the
tests check 2 px … n/2). Below 2–3 px the sampled screen lacks the power above Nyquist
(≈ 2.5 % of D at 2 px). The low-frequency part has its mean removed.

Frozen flow (``FrozenFlowScreen``): each layer's screen is a square buffer slightly
larger than the layer *window* (the region of the layer plane every runner source
samples), drawn by ``phase_screen`` at t = 0 and then *extruded* as the wind carries it:
each column or row the window's read needs beyond the buffer is drawn from the von
Kármán law conditioned on a stencil of the buffer (Assémat et al. 2006,
:mod:`~morfeo_calib.runner.screen_extension`), the opposite one dropped, so memory does
not grow with the run length. At time t the layer's OPD at a point x is
``screen(x − v t)``. The window is read at sub-pixel shifts by **bilinear interpolation**
(separable, two passes). Bilinear shifting low-passes the screen near the pixel scale by
a factor that varies with the sub-pixel phase; at the runner's pixel (half the
configuration's pupil pixel) that touches only scales well below a subaperture. The
extruded screen keeps the von Kármán structure function at separations within the
buffer (the tests check ≤ 3 % to half the buffer); beyond it the stencil's finite
memory loses part of the scales larger than the buffer when L0 exceeds it (measured:
D about 4 % low at 4 buffer sides for a buffer of L0; about 25 % low at L0 for a buffer
of L0/8) — the spatial statistics a frame sees are those of the window, the slow drifts
over many window crossings are slightly underestimated.

Layers (``atmosphere_layers``) sit at their *true* distance along the line of sight
(vertical height × airmass); each carries ``r0_layer = r0_los · f^(−3/5)`` with ``f`` its
Cn² fraction (normalised to sum 1), so the layers' phase variances add up to that of
``r0_los``. Wind (speed, direction) is a velocity in the pupil frame,
``v (cos dir, sin dir)``, x along array axis 1; the foreshortening of the wind
component along the elevation axis is neglected.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.runner.grid import Grid2D
from morfeo_calib.runner.screen_extension import (
    ExtrusionOperators,
    extrude,
    extrusion_operators,
)
from morfeo_calib.runner.von_karman import (  # noqa: F401  (re-exported)
    PSD_CONSTANT,
    VARIANCE_CONSTANT,
    von_karman_psd,
    von_karman_structure_function,
    von_karman_variance,
)
from morfeo_calib.units import DEG, NM

#: Sub-cells per side used to integrate the PSD over a low-frequency cell.
_SUB_CELLS = 8
#: Complex elements per low-frequency work array (bounds memory for many screens).
_CHUNK_ELEMENTS = 2_000_000


# ------------------------------------------------------------------ statistics
# (in :mod:`~morfeo_calib.runner.von_karman`, re-exported here)


# ------------------------------------------------------------------ generation


def _low_frequency_cells(df: float, ring: int, levels: int) -> np.ndarray:
    """Cells (centre x, centre y, side) [cycles/m] of the low-frequency tiling.

    The FFT lattice cells with |kx|, |ky| ≤ ``ring`` except the central one, then, inside
    the central cell, ``levels`` Lane levels of 3 × 3 cells of side Δf/3^p without their
    central cell (which the next level tiles).
    """
    cells = []
    for b in range(-ring, ring + 1):
        for a in range(-ring, ring + 1):
            if a or b:
                cells.append((a * df, b * df, df))
    for p in range(1, levels + 1):
        d = df / 3.0**p
        for b in (-1, 0, 1):
            for a in (-1, 0, 1):
                if a or b:
                    cells.append((a * d, b * d, d))
    return np.asarray(cells, dtype=float).reshape(-1, 3)


def _sparse_low_frequencies(
    n: int,
    pixel_m: float,
    r0_m: float,
    outer_scale_m: float,
    rng: np.random.Generator,
    count: int,
    ring: int,
    levels: int,
    sub_cells: int,
) -> np.ndarray:
    """The low-frequency part (count, n, n) [rad]: one random-frequency term per cell.

    Each cell carries its integrated PSD (``sub_cells``² midpoint rule) as the variance
    of a complex Gaussian amplitude, at a frequency drawn inside the cell with density
    ∝ W (a sub-cell chosen with probability ∝ its share, then uniform inside it), so the
    expected covariance equals that of the continuous spectrum over the cell.
    """
    cells = _low_frequency_cells(1.0 / (n * pixel_m), ring, levels)
    nc = len(cells)
    off = (np.arange(sub_cells) + 0.5) / sub_cells - 0.5
    sx = cells[:, None, None, 0] + off[None, None, :] * cells[:, None, None, 2]
    sy = cells[:, None, None, 1] + off[None, :, None] * cells[:, None, None, 2]
    sx, sy = np.broadcast_arrays(sx, sy)
    w = (
        von_karman_psd(np.hypot(sx, sy), r0_m, outer_scale_m)
        * (cells[:, None, None, 2] / sub_cells) ** 2
    )
    w = w.reshape(nc, -1)
    total = w.sum(axis=1)
    cdf = np.cumsum(w, axis=1) / total[:, None]
    u = rng.random((count, nc))
    pick = np.minimum((cdf[None, :, :] < u[:, :, None]).sum(axis=2), sub_cells**2 - 1)
    side = cells[:, 2] / sub_cells
    jitter = rng.random((count, nc, 2)) - 0.5
    fx = sx.reshape(nc, -1)[np.arange(nc)[None, :], pick] + jitter[..., 0] * side
    fy = sy.reshape(nc, -1)[np.arange(nc)[None, :], pick] + jitter[..., 1] * side
    amp = (rng.standard_normal((count, nc)) + 1j * rng.standard_normal((count, nc))) * np.sqrt(
        total
    )
    x = pixel_m * np.arange(n)
    ex = amp[..., None] * np.exp(2j * math.pi * fx[..., None] * x)  # (count, nc, n): x
    ey = np.exp(2j * math.pi * fy[..., None] * x)  # (count, nc, n): y (axis 0)
    # Re Σ_c ey[c, i] ex[c, j] as one real contraction; einsum's own loops, not BLAS:
    # batched small GEMMs with threaded OpenBLAS are slow on a loaded 2-core machine.
    p = np.concatenate([ey.real, -ey.imag], axis=1)
    q = np.concatenate([ex.real, ex.imag], axis=1)
    low = np.einsum("kci,kcj->kij", p, q)
    low -= low.mean(axis=(-2, -1), keepdims=True)
    return low


def phase_screen(
    n: int,
    pixel_m: float,
    r0_m: float,
    outer_scale_m: float,
    rng: np.random.Generator,
    *,
    subharmonic_levels: int = 3,
    low_frequency_ring: int = 2,
    count: int | None = None,
) -> np.ndarray:
    """Von Kármán phase screen(s) [rad at r0's wavelength] on an n × n grid of ``pixel_m``.

    FFT method for the lattice frequencies beyond ``low_frequency_ring``; the lattice
    cells within it and ``subharmonic_levels`` Lane subharmonic levels carry one
    random-frequency term each (module docstring). ``count`` screens are drawn at once as
    a (count, n, n) array; ``None`` returns one (n, n) screen. Deterministic for a given
    ``rng`` state.
    """
    if n < 2 * low_frequency_ring + 2:
        raise ValueError("screen too small for its low-frequency ring")
    k = 1 if count is None else int(count)
    df = 1.0 / (n * pixel_m)
    f1 = sfft.fftfreq(n, pixel_m)
    amp = np.sqrt(von_karman_psd(np.hypot(f1[None, :], f1[:, None]), r0_m, outer_scale_m)) * df
    lattice = np.abs(np.round(f1 / df))
    amp[(lattice[None, :] <= low_frequency_ring) & (lattice[:, None] <= low_frequency_ring)] = 0.0
    c = rng.standard_normal((k, n, n)) + 1j * rng.standard_normal((k, n, n))
    c *= amp
    screens = sfft.ifft2(c, axes=(-2, -1), workers=-1).real * (n * n)
    if low_frequency_ring > 0 or subharmonic_levels > 0:
        n_cells = (2 * low_frequency_ring + 1) ** 2 - 1 + 8 * subharmonic_levels
        chunk = max(1, _CHUNK_ELEMENTS // (n_cells * n))
        for s0 in range(0, k, chunk):
            screens[s0 : s0 + chunk] += _sparse_low_frequencies(
                n,
                pixel_m,
                r0_m,
                outer_scale_m,
                rng,
                min(chunk, k - s0),
                low_frequency_ring,
                subharmonic_levels,
                _SUB_CELLS,
            )
    return screens[0] if count is None else screens


# ------------------------------------------------------------------ layers


@dataclass(frozen=True)
class TurbulentLayer:
    """One turbulent layer of the runner's atmosphere (SI; see module docstring)."""

    height_m: float  # vertical, above the site
    distance_m: float  # along the line of sight: height × airmass
    fraction: float  # Cn² fraction, normalised
    r0_m: float  # at the reference wavelength, along the line of sight: r0_los f^(−3/5)
    wind_x_m_s: float
    wind_y_m_s: float

    @property
    def wind_speed_m_s(self) -> float:
        return math.hypot(self.wind_x_m_s, self.wind_y_m_s)


def atmosphere_layers(
    cfg: SystemConfig, zenith_angle_deg: float | None = None
) -> list[TurbulentLayer]:
    """The configuration's profile as runner layers; layers of zero Cn² are dropped."""
    atm = cfg.atmosphere
    x = derived.airmass(cfg, zenith_angle_deg)
    r0 = derived.r0_los_m(cfg, zenith_angle_deg)
    fr = np.asarray(atm.cn2_fractions, dtype=float)
    if fr.sum() <= 0:
        raise ValueError("the Cn² fractions sum to zero")
    fr = fr / fr.sum()
    out = []
    for h, f, v, d in zip(
        atm.heights_m, fr, atm.wind_speed_m_s, atm.wind_direction_deg, strict=True
    ):
        if f <= 0:
            continue
        a = d * DEG
        out.append(
            TurbulentLayer(
                height_m=float(h),
                distance_m=float(h) * x,
                fraction=float(f),
                r0_m=r0 * float(f) ** (-3.0 / 5.0),
                wind_x_m_s=float(v) * math.cos(a),
                wind_y_m_s=float(v) * math.sin(a),
            )
        )
    return out


class FrozenFlowScreen:
    """A layer's OPD screen [m] translated by its wind, read on a fixed window grid.

    ``window`` is the grid of the layer plane the runner samples (its pixel is the
    screen's pixel). The screen is a square n × n buffer (n = the window's larger side
    + 4, :meth:`side`) that the wind *extrudes*: when the window's read needs a column
    (row) beyond the buffer, a new one is drawn on that side by the conditional von
    Kármán law of :mod:`~morfeo_calib.runner.screen_extension` and the opposite one is
    dropped — memory and cost per frame do not depend on the run length. The initial
    buffer is :func:`phase_screen`. :meth:`window_opd` at time ``t`` returns the layer
    OPD on the window, ``screen(x − v t)``, by bilinear interpolation.

    The screen is a function of ``t`` alone: the column and row additions happen in one
    canonical order (by the time each becomes needed, columns first on a tie), whatever
    the sequence of reads; a read at an earlier time than the buffer holds regenerates
    the screen from its seed. ``duration_s`` bounds the times a read accepts (the run's
    length), not the memory.
    """

    def __init__(
        self,
        layer: TurbulentLayer,
        window: Grid2D,
        duration_s: float,
        rng: np.random.Generator,
        *,
        outer_scale_m: float,
        wavelength_m: float,
        subharmonic_levels: int = 3,
    ) -> None:
        if duration_s < 0:
            raise ValueError("duration_s must be ≥ 0")
        self.layer = layer
        self.grid = window
        self.duration_s = float(duration_s)
        d = window.pixel
        ny, nx = window.shape
        self._vx = layer.wind_x_m_s / d  # pixels per second
        self._vy = layer.wind_y_m_s / d
        self.n = self.side(layer, window, duration_s)
        self._outer_scale_m = float(outer_scale_m)
        self._subharmonic_levels = int(subharmonic_levels)
        self._to_opd = wavelength_m / (2.0 * math.pi)
        # Window pixel [0, 0] at time t reads the infinite screen at (x0 − vx t, y0 − vy t)
        # [px]; the buffer starts at (0, 0) with the window on the side the wind leaves.
        self._x0 = float(self.n - 3 - nx) if self._vx > 0 else 0.0
        self._y0 = float(self.n - 3 - ny) if self._vy > 0 else 0.0
        self._rng0 = copy.deepcopy(rng)
        self._ops: ExtrusionOperators | None = None
        self._restart()

    def _restart(self) -> None:
        """The buffer at t = 0 (drawn from the seed), no extrusion done."""
        self._rng = copy.deepcopy(self._rng0)
        phase = phase_screen(
            self.n,
            self.grid.pixel,
            self.layer.r0_m,
            self._outer_scale_m,
            self._rng,
            subharmonic_levels=self._subharmonic_levels,
        )
        self.opd = phase * self._to_opd
        self._done = [0, 0]  # columns, rows added so far
        self._bx = self._by = 0  # infinite-screen index of buffer [0, 0]

    @staticmethod
    def side(layer: TurbulentLayer, window: Grid2D, duration_s: float = 0.0) -> int:
        """Side [px] of the square screen buffer for ``window``: its larger side + 4
        (the bilinear read's extra pixel and a margin), independent of the wind and of
        the run length (``layer`` and ``duration_s`` are accepted for the callers' sake)."""
        ny, nx = window.shape
        return sfft.next_fast_len(max(nx, ny) + 4)

    # -------------------------------------------------------------- extrusion

    def _lead(self, axis: int) -> float:
        """``k0`` of the trigger times ``(c + k0)/|v|`` of the additions along ``axis``.

        Moving towards negative indices, column −c is needed once floor(x0 − v t) ≤ −c:
        ``k0 = x0 − 1``; towards positive ones, column n − 1 + c once the read's last
        column floor(x0 + v t) + size reaches it, drawn one pixel early:
        ``k0 = n − 2 − size − x0`` (the buffer's 4-pixel margin keeps the far side).
        """
        size = self.grid.shape[1 - axis]
        o = self._x0 if axis == 0 else self._y0
        pos = (self._vx if axis == 0 else self._vy) > 0
        return o - 1.0 if pos else self.n - 2.0 - size - o

    def _trigger(self, axis: int, c: int) -> float:
        """Time [s] from which the ``c``-th (≥ 1) addition along ``axis`` (0: columns,
        1: rows) is needed."""
        v = abs(self._vx if axis == 0 else self._vy)
        return (c + self._lead(axis)) / v

    def _needed(self, axis: int, t: float) -> int:
        """Additions along ``axis`` needed at time ``t``: #{c ≥ 1 : trigger(c) ≤ t}."""
        v = abs(self._vx if axis == 0 else self._vy)
        if v == 0.0:
            return 0
        c = max(0, int(math.floor(v * t - self._lead(axis))))
        while self._trigger(axis, c + 1) <= t:
            c += 1
        while c > 0 and self._trigger(axis, c) > t:
            c -= 1
        return c

    def _advance(self, t: float) -> None:
        target = [self._needed(0, t), self._needed(1, t)]
        if target[0] < self._done[0] or target[1] < self._done[1]:
            self._restart()
        if target == self._done:
            return
        if self._ops is None:
            self._ops = extrusion_operators(self.n, self.grid.pixel, self._outer_scale_m)
        ops = self._ops
        scale = self.layer.r0_m ** (-5.0 / 6.0) * self._to_opd
        sides = ("left" if self._vx > 0 else "right", "top" if self._vy > 0 else "bottom")
        steps = (-1 if self._vx > 0 else 1, -1 if self._vy > 0 else 1)
        while self._done != target:
            nxt = [
                self._trigger(a, self._done[a] + 1) if self._done[a] < target[a] else math.inf
                for a in (0, 1)
            ]
            a = 0 if nxt[0] <= nxt[1] else 1
            self.opd = extrude(self.opd, sides[a], ops, scale, self._rng)
            self._done[a] += 1
            if a == 0:
                self._bx += steps[0]
            else:
                self._by += steps[1]

    # -------------------------------------------------------------- reading

    def offsets(self, t: float) -> tuple[float, float]:
        """Infinite-screen coordinates (column, row) [px] read by window pixel [0, 0] at
        ``t``."""
        if t < -1e-12 or t > self.duration_s * (1 + 1e-12) + 1e-12:
            raise ValueError(
                f"t = {t} s outside the screen's run [0, {self.duration_s}] s; "
                "build the runner with a longer duration_s"
            )
        return self._x0 - self._vx * t, self._y0 - self._vy * t

    def window_opd(self, t: float) -> np.ndarray:
        """Layer OPD [m] on the window grid at time ``t`` [s], shape ``window.shape``."""
        ox, oy = self.offsets(t)
        self._advance(max(t, 0.0))
        ny, nx = self.grid.shape
        jx, iy = math.floor(ox), math.floor(oy)
        fx, fy = ox - jx, oy - iy
        jx = min(max(jx - self._bx, 0), self.n - nx - 1)
        iy = min(max(iy - self._by, 0), self.n - ny - 1)
        s = self.opd[iy : iy + ny + 1, jx : jx + nx + 1]
        a = s[:, :-1] + fx * (s[:, 1:] - s[:, :-1]) if fx else s[:, :-1]
        return a[:-1] + fy * (a[1:] - a[:-1]) if fy else a[:-1].copy()


def screen_pixel_m(cfg: SystemConfig, oversampling: int) -> float:
    """The runner's pupil (and screen) pixel [m]: D / (oversampling · pupil_samples)."""
    return cfg.telescope.diameter_m / (oversampling * cfg.telescope.pupil_samples)


def reference_wavelength_m(cfg: SystemConfig) -> float:
    return cfg.atmosphere.reference_wavelength_nm * NM
