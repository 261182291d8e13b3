"""LO-loop telemetry: the HDF5 layout the LO gain optimiser reads, its checks, its use.

Layout (one record per file; the runner or an RTC archive writes it the same way)::

    /             attrs: format = "morfeo_calib.lo_telemetry", format_version = 1,
                         configuration (str: the configuration's name),
                         rate_hz (float: the LO loop rate), delay_frames (float: the loop's
                         delay in LO frames), controller (JSON: {"kind": "iir", "gain",
                         "zeros", "poles"} or {"kind": "integrator", "gain", "leak"}),
                         modes (JSON list of mode names, e.g. ["tip", "tilt", "focus"]),
                         source (str: "runner", "rtc", …)
    /residual     (n, n_modes)  the measured modal residual e_m[k] of each LO frame (the
                                 LO reconstructor applied to the slopes), attrs units
                                 (tip/tilt: rad on the sky) and sha256
    /command      (n, n_modes)  the modal command c[k] the controller produced from e_m[k]
                                 (before the delay), attrs units and sha256
    /saturated    (n,) bool     optional: the RTC clipped a command in that frame

``sha256`` is :func:`~morfeo_calib.products.hdf5io.array_sha256` of the dataset.

Refusals (:class:`TelemetryRefused`, exit 2, ``reason`` names the check): ``layout``,
``checksum``, ``non_finite``, ``configuration``, ``rate``, ``too_short`` (the record must
hold ``MIN_SEGMENTS`` Welch segments at the lowest frequency of interest,
``n ≥ MIN_SEGMENTS · rate / f_min``), ``loop_open`` (no command at all), ``diverging``
(the residual's RMS over the last quarter above ``DIVERGENCE_RATIO`` × that of the first),
``saturated`` (more than ``SATURATION_FRACTION`` of the frames flagged or at the command's
extreme value exactly).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morfeo_calib.control.lo_gain import GainChoice, gain_from_pol, pseudo_open_loop
from morfeo_calib.control.transfer import TransferFunction, iir, integrator
from morfeo_calib.errors import MorfeoError

FORMAT = "morfeo_calib.lo_telemetry"
FORMAT_VERSION = 1
MIN_SEGMENTS = 8
DIVERGENCE_RATIO = 3.0
SATURATION_FRACTION = 0.005
#: Lowest frequency of interest by default [Hz] (the windshake's corner region).
DEFAULT_MIN_FREQUENCY_HZ = 0.5


class TelemetryRefused(MorfeoError):
    """LO telemetry the optimiser will not use; ``reason`` names the failed check."""

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(f"LO telemetry refused ({reason}): {message}")


@dataclass(frozen=True, eq=False)
class LOTelemetry:
    """One LO telemetry record (module docstring), SI."""

    configuration: str
    rate_hz: float
    delay_frames: float
    controller: dict
    modes: tuple[str, ...]
    units: tuple[str, ...]
    residual: np.ndarray
    command: np.ndarray
    saturated: np.ndarray | None = None
    source: str = "runner"

    @property
    def n_frames(self) -> int:
        return int(np.asarray(self.residual).shape[0])


def controller_tf(spec: dict) -> TransferFunction:
    """The controller of a telemetry's ``controller`` attribute."""
    kind = spec.get("kind")
    if kind == "iir":
        return iir(float(spec["gain"]), spec.get("zeros", ()), spec.get("poles", ()))
    if kind == "integrator":
        return integrator(float(spec["gain"]), float(spec.get("leak", 1.0)))
    raise TelemetryRefused("layout", f"unknown controller kind {kind!r}")


def write_lo_telemetry(path: str | Path, tel: LOTelemetry) -> Path:
    """Write ``tel`` atomically to ``path`` (module docstring)."""
    import h5py

    from morfeo_calib.misregistration.measured_io import _atomic
    from morfeo_calib.products.hdf5io import array_sha256

    r, c = np.asarray(tel.residual, float), np.asarray(tel.command, float)
    if r.shape != c.shape or r.ndim != 2 or r.shape[1] != len(tel.modes) != len(tel.units):
        raise ValueError("residual and command must be (n, n_modes) with one unit per mode")

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["configuration"] = tel.configuration
            f.attrs["rate_hz"] = float(tel.rate_hz)
            f.attrs["delay_frames"] = float(tel.delay_frames)
            f.attrs["controller"] = json.dumps(tel.controller)
            f.attrs["modes"] = json.dumps(list(tel.modes))
            f.attrs["source"] = tel.source
            for name, a in (("residual", r), ("command", c)):
                d = f.create_dataset(name, data=a)
                d.attrs["units"] = json.dumps(list(tel.units))
                d.attrs["sha256"] = array_sha256(a)
            if tel.saturated is not None:
                f.create_dataset("saturated", data=np.asarray(tel.saturated, dtype=bool))

    return _atomic(Path(path), write)


def read_lo_telemetry(path: str | Path) -> LOTelemetry:
    """Read one file, checking its layout and checksums (module docstring)."""
    import h5py

    from morfeo_calib.products.hdf5io import array_sha256

    p = Path(path)
    if not p.is_file():
        raise TelemetryRefused("layout", f"{p}: no such file")
    try:
        with h5py.File(p, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise TelemetryRefused("layout", f"{p}: not LO telemetry (format != {FORMAT!r})")
            if int(f.attrs.get("format_version", 0)) > FORMAT_VERSION:
                raise TelemetryRefused("layout", f"{p}: format_version newer than {FORMAT_VERSION}")
            for name in ("residual", "command"):
                if name not in f or "sha256" not in f[name].attrs:
                    raise TelemetryRefused("layout", f"{p}: needs dataset {name!r} with sha256")
            data = {n: np.asarray(f[n][()], dtype=float) for n in ("residual", "command")}
            for n, a in data.items():
                if array_sha256(a) != str(f[n].attrs["sha256"]):
                    raise TelemetryRefused("checksum", f"{p}: dataset {n!r} fails its sha256")
            units = tuple(json.loads(f["residual"].attrs.get("units", "[]")))
            sat = np.asarray(f["saturated"][()], dtype=bool) if "saturated" in f else None
            tel = LOTelemetry(
                configuration=str(f.attrs["configuration"]),
                rate_hz=float(f.attrs["rate_hz"]),
                delay_frames=float(f.attrs["delay_frames"]),
                controller=json.loads(f.attrs["controller"]),
                modes=tuple(json.loads(f.attrs["modes"])),
                units=units,
                residual=data["residual"],
                command=data["command"],
                saturated=sat,
                source=str(f.attrs.get("source", "")),
            )
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise TelemetryRefused("layout", f"{p}: unreadable ({exc})") from None
    r = tel.residual
    if r.ndim != 2 or r.shape != tel.command.shape or r.shape[1] != len(tel.modes):
        raise TelemetryRefused("layout", f"{p}: residual/command shapes {r.shape}")
    return tel


def check_telemetry(
    tel: LOTelemetry,
    *,
    configuration: str,
    rate_hz: float,
    min_frequency_hz: float = DEFAULT_MIN_FREQUENCY_HZ,
) -> None:
    """Refuse telemetry the optimiser must not use (module docstring)."""
    r, c = np.asarray(tel.residual), np.asarray(tel.command)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(c))):
        raise TelemetryRefused("non_finite", "residual or command holds NaN or infinity")
    if tel.configuration != configuration:
        raise TelemetryRefused(
            "configuration", f"recorded with {tel.configuration!r}, not {configuration!r}"
        )
    if not np.isclose(tel.rate_hz, rate_hz, rtol=1e-9):
        raise TelemetryRefused(
            "rate", f"recorded at {tel.rate_hz:g} Hz, the LO loop runs at {rate_hz:g} Hz"
        )
    need = int(np.ceil(MIN_SEGMENTS * rate_hz / min_frequency_hz))
    if tel.n_frames < need:
        raise TelemetryRefused(
            "too_short",
            f"{tel.n_frames} frames; {need} needed to resolve {min_frequency_hz:g} Hz "
            f"with {MIN_SEGMENTS} Welch segments",
        )
    if not np.any(c != 0.0):
        raise TelemetryRefused("loop_open", "every command is zero: the loop was open")
    q = tel.n_frames // 4
    first = np.sqrt(np.mean(r[:q] ** 2, axis=0))
    last = np.sqrt(np.mean(r[-q:] ** 2, axis=0))
    bad = last > DIVERGENCE_RATIO * np.maximum(first, np.finfo(float).tiny)
    if np.any(bad):
        modes = [m for m, b in zip(tel.modes, bad, strict=True) if b]
        raise TelemetryRefused("diverging", f"residual RMS grew over the record on {modes}")
    at_max = np.abs(c) >= np.max(np.abs(c), axis=0)
    flagged = at_max.any(axis=1) if tel.n_frames else np.zeros(0, bool)
    clip = np.sum(at_max, axis=0) > 1  # one frame holds the maximum unless clipped
    frac = float(np.mean(tel.saturated)) if tel.saturated is not None else 0.0
    frac = max(frac, float(np.mean(flagged)) if np.any(clip) else 0.0)
    if frac > SATURATION_FRACTION:
        raise TelemetryRefused("saturated", f"{100 * frac:.2f} % of the frames saturated")


def optimise_modes(
    tel: LOTelemetry, s_max: float, discard_frames: int | None = None
) -> dict[str, tuple[GainChoice, np.ndarray, np.ndarray]]:
    """Per mode: POL with the telemetry's delay, Welch PSD, noise floor and the optimal
    robust gain of the telemetry's controller family: ``{mode: (choice, f, psd)}``."""
    ctrl = controller_tf(tel.controller)
    skip = int(np.ceil(tel.delay_frames)) + 1 if discard_frames is None else discard_frames
    pol = pseudo_open_loop(tel.residual, tel.command, tel.delay_frames)[skip:]
    return {
        m: gain_from_pol(pol[:, i], ctrl, tel.delay_frames, tel.rate_hz, s_max)
        for i, m in enumerate(tel.modes)
    }
