"""Ref-loop telemetry of one observation: the HDF5 file ``ncpa update`` fits LUT entries from.

Layout (one observation per file; docs/ncpa.md)::

    /                     attrs: format = "morfeo_calib.ncpa_telemetry", format_version = 1,
                                 observation (str), dm_modes (JSON {DM name: n_modes})
    /time_s               (n,)              s, increasing
    /modal_offsets        (n, n_dm_modes)   m: the Ref loop's total modal offset r(k) applied
                                            to the HO loop (preset included), DM modes
                                            stacked in configuration order
    /elevation_deg        (n,)              deg
    /derotation_deg       (n,)              deg
    /sodium_altitude_m    (n,)              m (mean altitude of the sodium layer)
    /converged            (n,) bool         optional: the loop was closed and converged

:func:`write_telemetry` checks its arguments and writes atomically (the runner or the RTC
archive calls it); :func:`read_telemetry` refuses a file that is not of that layout, has
mismatched lengths or non-finite values (:class:`TelemetryError`, exit 2).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morfeo_calib.errors import MorfeoError
from morfeo_calib.misregistration.measured_io import _atomic

FORMAT = "morfeo_calib.ncpa_telemetry"
FORMAT_VERSION = 1
_SERIES = ("elevation_deg", "derotation_deg", "sodium_altitude_m")


class TelemetryError(MorfeoError):
    """Telemetry that cannot be used (layout, shape, non-finite values)."""


@dataclass(frozen=True, eq=False)
class Observation:
    """One observation's telemetry (module docstring), SI."""

    name: str
    time_s: np.ndarray
    modal_offsets: np.ndarray
    elevation_deg: np.ndarray
    derotation_deg: np.ndarray
    sodium_altitude_m: np.ndarray
    converged: np.ndarray
    dm_modes: dict[str, int]

    def __post_init__(self) -> None:
        problems = _problems(self)
        if problems:
            raise TelemetryError(f"telemetry {self.name}: " + "; ".join(problems))


def _problems(o: Observation) -> list[str]:
    out = []
    t = np.asarray(o.time_s)
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 1:
        return [f"time_s must be a non-empty 1-D array (shape {t.shape})"]
    r = np.asarray(o.modal_offsets)
    if r.ndim != 2 or r.shape[0] != n:
        out.append(f"modal_offsets must be (n_samples={n}, n_dm_modes), got {r.shape}")
    elif sum(o.dm_modes.values()) != r.shape[1]:
        out.append(
            f"modal_offsets has {r.shape[1]} modes, dm_modes {o.dm_modes} sum to "
            f"{sum(o.dm_modes.values())}"
        )
    for name in _SERIES + ("converged",):
        v = np.asarray(getattr(o, name))
        if v.shape != (n,):
            out.append(f"{name} must have shape ({n},), got {v.shape}")
    for name in ("time_s", "modal_offsets") + _SERIES:
        v = np.asarray(getattr(o, name))
        if v.dtype.kind not in "fiu" or not np.all(np.isfinite(v)):
            bad = (
                int(np.size(v) - np.count_nonzero(np.isfinite(v))) if v.dtype.kind in "fiu" else "?"
            )
            out.append(f"{name} holds non-finite or non-numeric values ({bad} bad)")
    if not out and n > 1 and np.any(np.diff(t) <= 0):
        out.append("time_s must increase strictly")
    return out


def write_telemetry(path: str | Path, obs: Observation) -> Path:
    """Write ``obs`` (already checked on construction) atomically to ``path``."""
    import h5py

    p = Path(path)

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["observation"] = obs.name
            f.attrs["dm_modes"] = json.dumps(obs.dm_modes)
            for name, unit in (
                ("time_s", "s"),
                ("modal_offsets", "m"),
                ("elevation_deg", "deg"),
                ("derotation_deg", "deg"),
                ("sodium_altitude_m", "m"),
            ):
                d = f.create_dataset(name, data=np.asarray(getattr(obs, name), dtype=float))
                d.attrs["units"] = unit
            f.create_dataset("converged", data=np.asarray(obs.converged, dtype=bool))

    return _atomic(p, write)


def read_telemetry(path: str | Path) -> Observation:
    """Read and check one telemetry file (module docstring)."""
    import h5py

    p = Path(path)
    if not p.is_file():
        raise TelemetryError(f"--telemetry {p}: no such file")
    try:
        with h5py.File(p, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise TelemetryError(f"{p}: not NCPA telemetry (attribute format != {FORMAT!r})")
            if int(f.attrs.get("format_version", 0)) > FORMAT_VERSION:
                raise TelemetryError(f"{p}: format_version newer than {FORMAT_VERSION}")
            missing = [n for n in ("time_s", "modal_offsets", *_SERIES) if n not in f]
            if missing:
                raise TelemetryError(f"{p}: missing dataset(s) {missing}")
            data = {n: np.asarray(f[n][()]) for n in ("time_s", "modal_offsets", *_SERIES)}
            n = data["time_s"].shape[0] if data["time_s"].ndim == 1 else 0
            conv = (
                np.asarray(f["converged"][()], dtype=bool) if "converged" in f else np.ones(n, bool)
            )
            dm_modes = {
                str(k): int(v) for k, v in json.loads(f.attrs.get("dm_modes", "{}")).items()
            }
            name = str(f.attrs.get("observation", p.stem))
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        raise TelemetryError(f"{p}: unreadable telemetry ({exc})") from None
    return Observation(name=f"{name} ({p.name})", converged=conv, dm_modes=dm_modes, **data)
