"""Tip-tilt windshake and vibrations of the telescope for the runner's truth (issue 31).

Seed Sec. "Tip-Tilt Temporal Filter Design": the tip-tilt modes carry a strong
disturbance from windshake and vibrations of M2 — more than 10 µm RMS, most of its energy
below about 1 Hz (the ESO Telescope Wavefront Perturbations Data Package, ESO-271292,
45° zenith, windscreen deployed, 8 m/s frontal wind at M2). That data package is not
available here, so the disturbance is either

* a **tabulated PSD** (:func:`read_psd`: CSV, HDF5 or FITS, frequency [Hz] and the
  one-sided PSD of tip and tilt with their units), or
* the **parametric windshake model** (:class:`WindshakeModel`, an assumption): per axis
  a one-sided PSD ``S(f) = S₀ / (1 + (f/f_c)^n)`` — flat below the corner, ``f⁻ⁿ`` above
  (``n = 4``: the response of a structure to wind-pressure forcing past its corner,
  a second-order low-pass) — with ``f_c = 0.5 Hz`` so that 96 % of the variance lies
  below 1 Hz (seed), and ``S₀ = σ² / (f_c · (π/n)/sin(π/n))`` so that ``∫₀^∞ S = σ²``.
  Its RMS defaults to the seed's 10 µm RMS of tip-tilt wavefront, read as the Zernike
  tip and tilt coefficients together (``a₂² + a₃² = (10 µm)²``, 7.07 µm per axis), an
  angle of ``4a/D`` per axis on the sky (:func:`zernike_tilt_angle`),

plus optional **narrow lines** (:class:`VibrationLine`: frequency [Hz], RMS [rad], mode
``tip`` or ``tilt``), sinusoids of seeded random phase.

Signals are line-of-sight tip and tilt angles [rad] on the sky (x then y, the slopes'
axes), sampled instantaneously at the loop rate; PSDs are one-sided [rad²/Hz], so the
variance is ``∫ S(f) df`` from 0 to the Nyquist frequency.

Synthesis (:func:`tip_tilt_series`): random-phase spectral representation (Shinozuka &
Deodatis 1991, Appl. Mech. Rev. 44, 191) on a record ``length_factor`` times longer
than asked, ``L`` samples at rate ``f_s``: ``x[m] = Σ_k √(2 S(f_k) Δf) cos(2π f_k m/f_s
+ φ_k)``, ``f_k = k Δf``, ``Δf = f_s/L``, ``k = 1 … L/2 − 1``, ``φ_k`` uniform — the
variance over the long record is exactly ``Σ_k S(f_k) Δf``; power below ``Δf`` (and
the DC) is not generated. The first ``n`` samples are returned. Seeded: the same seed
gives the same series.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.integrate import trapezoid

from morfeo_calib.errors import MorfeoError
from morfeo_calib.units import ARCSEC

#: Seed: "more than 10 µm RMS" of M2 tip-tilt windshake, read as Zernike coefficients [m].
SEED_WINDSHAKE_RMS_M = 10e-6
#: Corner frequency [Hz] of the parametric model: 96 % of the variance below 1 Hz.
SEED_WINDSHAKE_CORNER_HZ = 0.5
#: Roll-off exponent of the parametric model above its corner.
SEED_WINDSHAKE_ORDER = 4.0

#: PSD units accepted in files → factor to rad²/Hz.
PSD_UNITS = {
    "rad2/hz": 1.0,
    "rad^2/hz": 1.0,
    "arcsec2/hz": ARCSEC**2,
    "arcsec^2/hz": ARCSEC**2,
    "mas2/hz": (1e-3 * ARCSEC) ** 2,
    "mas^2/hz": (1e-3 * ARCSEC) ** 2,
}

PSDFunction = Callable[[np.ndarray], np.ndarray]


class PSDFileError(MorfeoError):
    """A disturbance PSD file that cannot be read as one (usage error, exit code 2)."""


def zernike_tilt_angle(coefficient_m: float, diameter_m: float) -> float:
    """Sky angle [rad] of a Zernike tip (or tilt) of RMS coefficient ``coefficient_m``
    [m] on a pupil of ``diameter_m``: ``Z₂ = 2ρ cos θ`` has the gradient ``4a/D``."""
    return 4.0 * coefficient_m / diameter_m


@dataclass(frozen=True)
class WindshakeModel:
    """Parametric windshake PSD per axis (module docstring): RMS [rad] of tip and of tilt,
    corner [Hz], roll-off exponent ``order`` (> 1)."""

    rms_rad: tuple[float, float]
    corner_hz: float = SEED_WINDSHAKE_CORNER_HZ
    order: float = SEED_WINDSHAKE_ORDER

    def __post_init__(self):
        if len(self.rms_rad) != 2 or min(self.rms_rad) < 0:
            raise ValueError(f"rms_rad must be two non-negative values, got {self.rms_rad}")
        if not (self.corner_hz > 0 and self.order > 1):
            raise ValueError("corner_hz must be positive and order above 1")

    @classmethod
    def seed(cls, diameter_m: float) -> WindshakeModel:
        """The seed's 10 µm RMS (tip and tilt together), 0.5 Hz corner, f⁻⁴."""
        a = SEED_WINDSHAKE_RMS_M / math.sqrt(2.0)
        theta = zernike_tilt_angle(a, diameter_m)
        return cls((theta, theta))

    def plateau(self) -> np.ndarray:
        """``S₀`` per axis [rad²/Hz]."""
        n = self.order
        norm = self.corner_hz * (math.pi / n) / math.sin(math.pi / n)
        return np.asarray(self.rms_rad, dtype=float) ** 2 / norm

    def __call__(self, f: np.ndarray) -> np.ndarray:
        """One-sided PSD (len(f), 2) [rad²/Hz]."""
        f = np.asarray(f, dtype=float)
        shape = 1.0 / (1.0 + (np.abs(f) / self.corner_hz) ** self.order)
        return shape[:, None] * self.plateau()[None, :]


@dataclass(frozen=True)
class TabulatedPSD:
    """A tabulated one-sided PSD: ``frequency_hz`` (n,) increasing and positive, ``psd``
    (n, 2) [rad²/Hz] of tip and tilt. Between points it is interpolated linearly in
    log-log (linearly where a value is zero); outside the table it is zero."""

    frequency_hz: np.ndarray
    psd: np.ndarray

    def __post_init__(self):
        f = np.asarray(self.frequency_hz, dtype=float)
        p = np.asarray(self.psd, dtype=float)
        if p.ndim == 1:
            p = np.column_stack([p, p])
        if f.ndim != 1 or f.size < 2 or p.shape != (f.size, 2):
            raise ValueError("a PSD table needs n ≥ 2 frequencies and (n,) or (n, 2) values")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(p))):
            raise ValueError("PSD table holds non-finite values")
        if f[0] <= 0 or np.any(np.diff(f) <= 0):
            raise ValueError("PSD frequencies must be positive and strictly increasing")
        if np.any(p < 0):
            raise ValueError("PSD values must be non-negative")
        object.__setattr__(self, "frequency_hz", f)
        object.__setattr__(self, "psd", p)

    def __call__(self, f: np.ndarray) -> np.ndarray:
        f = np.asarray(f, dtype=float)
        out = np.zeros((f.size, 2))
        inside = (f >= self.frequency_hz[0]) & (f <= self.frequency_hz[-1])
        lf = np.log(self.frequency_hz)
        for j in range(2):
            p = self.psd[:, j]
            if np.all(p > 0):
                out[inside, j] = np.exp(np.interp(np.log(f[inside]), lf, np.log(p)))
            else:
                out[inside, j] = np.interp(f[inside], self.frequency_hz, p)
        return out


@dataclass(frozen=True)
class VibrationLine:
    """A narrow vibration: ``frequency_hz``, ``rms_rad`` (amplitude √2 × RMS) on ``mode``."""

    frequency_hz: float
    rms_rad: float
    mode: Literal["tip", "tilt"] = "tip"

    def __post_init__(self):
        if not (self.frequency_hz > 0 and self.rms_rad >= 0):
            raise ValueError("a vibration line needs a positive frequency and RMS ≥ 0")
        if self.mode not in ("tip", "tilt"):
            raise ValueError(f"vibration mode must be 'tip' or 'tilt', got {self.mode!r}")


def tip_tilt_series(
    psd: PSDFunction,
    n_samples: int,
    rate_hz: float,
    seed: int,
    lines: Sequence[VibrationLine] = (),
    length_factor: int = 4,
) -> np.ndarray:
    """Seeded tip-tilt disturbance (n_samples, 2) [rad] at ``rate_hz`` (module docstring).

    ``psd(f)`` returns (len(f), 2) one-sided PSDs [rad²/Hz]; lines are added as
    sinusoids of random phase (amplitude ``√2 · rms``).
    """
    if n_samples < 1 or rate_hz <= 0 or length_factor < 1:
        raise ValueError("n_samples, rate_hz and length_factor must be positive")
    big = 2 * ((n_samples * length_factor + 1) // 2)  # even record length L
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x3A5E]))
    df = rate_hz / big
    k = np.arange(1, big // 2)
    s = np.asarray(psd(k * df), dtype=float)
    if s.shape != (k.size, 2) or np.any(~np.isfinite(s)) or np.any(s < 0):
        raise ValueError("psd(f) must return finite non-negative (len(f), 2) values")
    amp = np.sqrt(2.0 * s * df)
    phase = rng.uniform(0.0, 2.0 * np.pi, amp.shape)
    spec = np.zeros((big // 2 + 1, 2), dtype=complex)
    spec[1 : big // 2] = 0.5 * big * amp * np.exp(1j * phase)
    x = np.fft.irfft(spec, n=big, axis=0)[:n_samples]
    t = np.arange(n_samples) / rate_hz
    for line in lines:
        ph = rng.uniform(0.0, 2.0 * np.pi)
        col = 0 if line.mode == "tip" else 1
        x[:, col] += math.sqrt(2.0) * line.rms_rad * np.cos(2 * np.pi * line.frequency_hz * t + ph)
    return x


def band_variance(psd: PSDFunction, f_lo: float, f_hi: float, n: int = 20001) -> np.ndarray:
    """``∫ S df`` over [f_lo, f_hi] per axis [rad²] (trapezoid on a log grid)."""
    f = np.geomspace(f_lo, f_hi, n)
    return trapezoid(psd(f), f, axis=0)


# --------------------------------------------------------------------- in the runner


class TiltedScreen:
    """A runner layer screen (``window_opd(t)``, ``grid``) with a tip-tilt plane added:
    ``OPD + θx(t)·x + θy(t)·y`` [m] on the layer's window grid, ``θ(t) = series[k]``
    [rad] with ``k = round(t · rate_hz)`` (held beyond the series' end). A plane is a
    tilt at every altitude, so every beam from infinity — NGS, science — sees this tip-tilt
    (plus a piston), exactly: the telescope's windshake, which no controller is told of.
    An LGS beam crosses a layer at altitude ``h`` compressed by ``1 − h/H`` and sees the
    tilt scaled by that factor (M2 windshake would reach it unscaled; the LGS tip-tilt is
    filtered by ``F_TTF`` in either case)."""

    def __init__(self, screen, series_rad: np.ndarray, rate_hz: float):
        self.screen = screen
        self.grid = screen.grid
        self.series = np.asarray(series_rad, dtype=float)
        if self.series.ndim != 2 or self.series.shape[1] != 2 or rate_hz <= 0:
            raise ValueError("series must be (n, 2) [rad] at a positive rate")
        self.rate_hz = float(rate_hz)
        self._x, self._y = self.grid.coordinates()

    def __getattr__(self, name: str):
        # everything else (layer, duration_s, …) is the wrapped screen's
        if name == "screen":
            raise AttributeError(name)
        return getattr(self.screen, name)

    def tilt_at(self, t: float) -> np.ndarray:
        k = min(max(int(round(t * self.rate_hz)), 0), len(self.series) - 1)
        return self.series[k]

    def window_opd(self, t: float) -> np.ndarray:
        tx, ty = self.tilt_at(t)
        return self.screen.window_opd(t) + tx * self._x + ty * self._y


def add_windshake(pm, series_rad: np.ndarray, rate_hz: float) -> None:
    """Give the runner's physical model ``pm`` the tip-tilt disturbance ``series_rad``
    ((n, 2) [rad] at ``rate_hz``) on its lowest layer (:class:`TiltedScreen`), in place."""
    if not pm.screens:
        raise ValueError("the physical model has no atmosphere to carry the windshake")
    k = min(range(len(pm.screens)), key=lambda i: pm.screens[i].layer.height_m)
    pm.screens[k] = TiltedScreen(pm.screens[k], series_rad, rate_hz)


# ------------------------------------------------------------------------------ files


def _unit_factor(unit: str, where: str) -> float:
    key = unit.strip().lower().replace(" ", "").replace("²", "2")
    if key not in PSD_UNITS:
        raise PSDFileError(f"{where}: PSD unit {unit!r} not one of rad2/Hz, arcsec2/Hz, mas2/Hz")
    return PSD_UNITS[key]


def _table(f, tip, tilt, unit: str, where: str, f_unit: str = "Hz") -> TabulatedPSD:
    if f_unit.strip().lower() != "hz":
        raise PSDFileError(f"{where}: frequency unit {f_unit!r}, expected Hz")
    k = _unit_factor(unit, where)
    try:
        return TabulatedPSD(np.asarray(f, float), k * np.column_stack([tip, tilt]))
    except ValueError as exc:
        raise PSDFileError(f"{where}: {exc}") from None


def _read_csv(path: Path) -> TabulatedPSD:
    """Header ``frequency [Hz], tip [UNIT], tilt [UNIT]`` (or one ``psd [UNIT]`` column for
    both axes); ``#`` lines are comments."""
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise PSDFileError(f"{path}: a PSD CSV needs a header and at least two rows")
    head = [h.strip() for h in rows[0]]

    def unit(h: str) -> tuple[str, str]:
        if "[" not in h or not h.endswith("]"):
            raise PSDFileError(f"{path}: column {h!r} has no [unit]")
        name, u = h[:-1].split("[", 1)
        return name.strip().lower(), u

    cols = [unit(h) for h in head]
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]])
    except ValueError:
        raise PSDFileError(f"{path}: non-numeric PSD value") from None
    names = [c[0] for c in cols]
    if names[0] != "frequency" or names[1:] not in (["tip", "tilt"], ["psd"]):
        raise PSDFileError(f"{path}: columns must be frequency, tip, tilt (or frequency, psd)")
    tilt = data[:, 2] if len(names) == 3 else data[:, 1]
    if len(names) == 3 and cols[1][1] != cols[2][1]:
        raise PSDFileError(f"{path}: tip and tilt must share one unit")
    return _table(data[:, 0], data[:, 1], tilt, cols[1][1], str(path), cols[0][1])


def _read_hdf5(path: Path) -> TabulatedPSD:
    """Datasets ``frequency`` (attribute ``units`` = Hz) and ``psd`` ((n,) or (n, 2)
    tip, tilt; attribute ``units``)."""
    import h5py

    with h5py.File(path, "r") as h:
        for name in ("frequency", "psd"):
            if name not in h or "units" not in h[name].attrs:
                raise PSDFileError(f"{path}: needs dataset {name!r} with a 'units' attribute")
        f, p = h["frequency"][()], h["psd"][()]
        fu, pu = (str(h[n].attrs["units"]) for n in ("frequency", "psd"))
    p = np.asarray(p, float)
    tip, tilt = (p, p) if p.ndim == 1 else (p[:, 0], p[:, 1])
    return _table(f, tip, tilt, pu, str(path), fu)


def _read_fits(path: Path) -> TabulatedPSD:
    """First binary table: columns FREQUENCY and TIP, TILT (or PSD), with TUNITs."""
    from astropy.io import fits

    with fits.open(path) as hdul:
        tab = next((h for h in hdul if isinstance(h, fits.BinTableHDU)), None)
        if tab is None:
            raise PSDFileError(f"{path}: no binary table")
        cols = {c.name.upper(): c for c in tab.columns}
        if "FREQUENCY" not in cols or not ({"TIP", "TILT"} <= cols.keys() or "PSD" in cols):
            raise PSDFileError(f"{path}: columns must be FREQUENCY, TIP, TILT (or PSD)")
        names = ("TIP", "TILT") if "TIP" in cols else ("PSD", "PSD")
        units = {cols[n].unit for n in names}
        if len(units) != 1 or None in units or cols["FREQUENCY"].unit is None:
            raise PSDFileError(f"{path}: every column needs one TUNIT")
        d = tab.data
        return _table(
            d["FREQUENCY"], d[names[0]], d[names[1]], units.pop(), str(path),
            cols["FREQUENCY"].unit,
        )  # fmt: skip


def read_psd(path: str | Path) -> TabulatedPSD:
    """A tabulated tip-tilt PSD from a ``.csv``, ``.h5``/``.hdf5`` or ``.fits`` file."""
    p = Path(path)
    if not p.is_file():
        raise PSDFileError(f"PSD file {p} does not exist")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return _read_csv(p)
    if suffix in (".h5", ".hdf5"):
        return _read_hdf5(p)
    if suffix in (".fits", ".fit"):
        return _read_fits(p)
    raise PSDFileError(f"PSD file {p}: unknown format {suffix!r} (csv, h5, hdf5, fits)")
