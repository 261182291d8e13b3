"""Reading and writing measured interaction matrices (HDF5, FITS) and probe telemetry.

HDF5 layout (h5py; root attributes ``format = "morfeo_calib.measured_interaction"``,
``version = 1``), one group ``/<wfs>/<dm>`` per pair holding **either**

* a measured matrix: dataset ``matrix`` (n_slopes × n_probes, float, attribute
  ``units = "rad/m"``: rad of slope per m RMS of mode), group attributes ``probe_modes``
  (int array, Noll-like 1-based indices into the DM's modal basis), ``zenith_angle_deg``
  and, optionally, ``noise_rms`` [rad/m]: one number, or one per probe (1-D, n_probes)
  when the noise differs between probes; or
* probe telemetry: datasets ``slopes`` (n_frames × n_slopes) [rad] and ``commands``
  (n_frames × n_probes) [m RMS of mode], group attributes ``frame_rate_hz``,
  ``frequencies_hz`` (one per probe), ``probe_modes`` and ``zenith_angle_deg``;
  :func:`read_measured` demodulates it with
  :func:`~morfeo_calib.misregistration.demodulation.demodulate` (the noise of each
  demodulated column becomes the per-probe ``noise_rms``).

Checksums: the writers store the SHA-256 of each array (little-endian float64, C order)
as the attribute ``sha256`` of the dataset (``matrix``, ``slopes``, ``commands``); the
reader recomputes it and refuses an array that no longer matches (bit flips or edits
after writing), naming the pair. A file without checksums (another writer) is read
unchecked.

FITS layout (astropy, optional: the ``fits`` extra): one image HDU per pair (the primary
HDU and/or image extensions; an empty primary is skipped) with header keywords ``WFS``,
``DM``, ``PROBES`` (comma-separated mode indices), ``ZENITH`` [deg], optional
``NOISERMS`` [rad/m] (one number) or ``NOISEPRB`` (comma-separated, one per probe), and
``SHA256`` (the checksum of ``MeasuredInteraction.matrix`` as above). The image has
NAXIS1 = n_slopes and NAXIS2 = n_probes, i.e. numpy shape ``(n_probes, n_slopes)`` as
astropy reads it: the **transpose** of ``MeasuredInteraction.matrix`` (the writer
transposes, the reader transposes back).

:func:`write_telemetry` writes one pair's record in that layout.
:func:`read_measured` recognises the format by its magic bytes (the HDF5 signature
``\\x89HDF\\r\\n\\x1a\\n`` or FITS ``SIMPLE  =``). Every problem — unknown format, missing
group, dataset or attribute, wrong dtype or shape — raises
:class:`~morfeo_calib.misregistration.measurement.BadMeasurement` naming the file, the
pair and the field; an HDF5 file whose structures cannot be read past its header
(truncated, corrupted) raises :class:`~morfeo_calib.errors.ProductIntegrityError`
(exit 3) naming the file. :func:`write_measured` writes HDF5 atomically (temporary file in
the same directory, fsync, ``os.replace``).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from morfeo_calib.errors import MorfeoError, ProductIntegrityError
from morfeo_calib.misregistration.demodulation import demodulate
from morfeo_calib.misregistration.measurement import BadMeasurement, MeasuredInteraction

FORMAT = "morfeo_calib.measured_interaction"
VERSION = 1
UNITS = "rad/m"
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
FITS_MAGIC = b"SIMPLE  ="


def _astropy_fits():
    try:
        from astropy.io import fits
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MorfeoError(
            "reading or writing FITS needs astropy: install the 'fits' extra "
            "(pip install 'morfeo_calib[fits]')"
        ) from exc
    return fits


def detect_format(path: str | Path) -> str:
    """``"hdf5"`` or ``"fits"`` from the file's first bytes; BadMeasurement otherwise."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(len(HDF5_MAGIC) + 1)
    except OSError as exc:
        raise BadMeasurement(f"{p}: cannot read measured interactions ({exc})") from exc
    if head.startswith(HDF5_MAGIC):
        return "hdf5"
    if head.startswith(FITS_MAGIC):
        return "fits"
    raise BadMeasurement(
        f"{p}: unknown format (neither an HDF5 nor a FITS file; first bytes {head[:9]!r})"
    )


def read_measured(path: str | Path) -> list[MeasuredInteraction]:
    """All measured interactions in ``path`` (HDF5 matrices or telemetry, or FITS)."""
    p = Path(path)
    return _read_hdf5(p) if detect_format(p) == "hdf5" else _read_fits(p)


# ----------------------------------------------------------------------------- HDF5


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 (hex) of an array as little-endian float64 in C order."""
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()


def _verify(a: np.ndarray, stored, where: str, name: str) -> None:
    if stored is None:
        return
    if isinstance(stored, bytes):
        stored = stored.decode()
    if array_sha256(a) != str(stored):
        raise BadMeasurement(
            f"{where}: checksum mismatch: {name!r} was altered after it was written "
            "(corrupted file?)"
        )


def _noise(value, where: str, n_probes: int, key: str = "noise_rms"):
    """A noise attribute: one number or one per probe (1-D)."""
    a = np.asarray(value)
    if a.ndim == 0 or a.size == 1 and a.ndim == 1 and n_probes != 1:
        return _as_float(value, where, key)
    if a.ndim != 1 or a.size != n_probes or not np.issubdtype(a.dtype, np.number):
        raise BadMeasurement(
            f"{where}: {key!r} must be one number or one per probe ({n_probes}), got {value!r}"
        )
    v = a.astype(float)
    if not np.all(np.isfinite(v)):
        raise BadMeasurement(f"{where}: {key!r} must be finite, got {v.tolist()}")
    return v


def _attr(obj, key: str, where: str, required: bool = True):
    if key not in obj.attrs:
        if required:
            raise BadMeasurement(f"{where}: missing attribute {key!r}")
        return None
    return obj.attrs[key]


def _as_float(value, where: str, key: str) -> float:
    a = np.asarray(value)
    if a.size != 1 or not (
        np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
    ):
        raise BadMeasurement(f"{where}: attribute {key!r} must be a number, got {value!r}")
    v = float(a.reshape(()))
    if not np.isfinite(v):
        raise BadMeasurement(f"{where}: attribute {key!r} must be finite, got {v}")
    return v


def _as_modes(value, where: str, key: str = "probe_modes") -> tuple[int, ...]:
    a = np.atleast_1d(np.asarray(value))
    if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer):
        raise BadMeasurement(
            f"{where}: {key!r} must be a non-empty 1-D integer array, got {value!r}"
        )
    if np.any(a < 1):
        raise BadMeasurement(f"{where}: {key!r} are 1-based mode indices, got {a.tolist()}")
    return tuple(int(x) for x in a)


def _float_dataset(grp, key: str, where: str, ndim: int = 2) -> np.ndarray:
    if key not in grp:
        raise BadMeasurement(f"{where}: missing dataset {key!r}")
    ds = grp[key]
    if not isinstance(ds, h5py.Dataset):
        raise BadMeasurement(f"{where}: {key!r} is not a dataset")
    if not (np.issubdtype(ds.dtype, np.floating) or np.issubdtype(ds.dtype, np.integer)):
        raise BadMeasurement(f"{where}: dataset {key!r} has dtype {ds.dtype}, expected float")
    if ds.ndim != ndim:
        raise BadMeasurement(f"{where}: dataset {key!r} has shape {ds.shape}, expected 2-D")
    return np.asarray(ds[()], dtype=float)


def _read_hdf5(p: Path) -> list[MeasuredInteraction]:
    try:
        fh = h5py.File(p, "r")
    except OSError as exc:
        raise BadMeasurement(f"{p}: cannot open as HDF5 ({exc})") from exc
    try:
        with fh:
            return _read_open_hdf5(fh, p)
    except OSError as exc:  # HDF5 met corrupted or truncated structures while reading
        raise ProductIntegrityError(
            f"{p}: corrupt or truncated HDF5 file, cannot be read ({exc})"
        ) from None


def _read_open_hdf5(fh, p: Path) -> list[MeasuredInteraction]:
    out: list[MeasuredInteraction] = []
    fmt = _attr(fh, "format", f"{p}")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt != FORMAT:
        raise BadMeasurement(f"{p}: attribute 'format' is {fmt!r}, expected {FORMAT!r}")
    version = _as_float(_attr(fh, "version", f"{p}"), f"{p}", "version")
    if version != VERSION:
        raise BadMeasurement(f"{p}: unsupported version {version:g} (this reader: {VERSION})")
    for wfs in sorted(fh):
        if not isinstance(fh[wfs], h5py.Group):
            raise BadMeasurement(f"{p}: /{wfs} is not a group (expected /<wfs>/<dm>)")
        for dm in sorted(fh[wfs]):
            grp = fh[wfs][dm]
            where = f"{p}: pair {wfs}/{dm}"
            if not isinstance(grp, h5py.Group):
                raise BadMeasurement(f"{where}: /{wfs}/{dm} is not a group")
            out.append(_read_group(grp, wfs, dm, where, str(p)))
    if not out:
        raise BadMeasurement(f"{p}: no /<wfs>/<dm> group")
    return out


def _read_group(grp, wfs: str, dm: str, where: str, source: str) -> MeasuredInteraction:
    modes = _as_modes(_attr(grp, "probe_modes", where), where)
    zenith = _as_float(_attr(grp, "zenith_angle_deg", where), where, "zenith_angle_deg")
    telemetry = "matrix" not in grp
    if "matrix" in grp:
        matrix = _float_dataset(grp, "matrix", where)
        units = grp["matrix"].attrs.get("units")
        if isinstance(units, bytes):
            units = units.decode()
        if units is not None and units != UNITS:
            raise BadMeasurement(f"{where}: 'matrix' units {units!r}, expected {UNITS!r}")
        _verify(matrix, grp["matrix"].attrs.get("sha256"), where, "matrix")
        noise = _attr(grp, "noise_rms", where, required=False)
        noise = None if noise is None else _noise(noise, where, len(modes))
    elif "slopes" in grp or "commands" in grp:
        slopes = _float_dataset(grp, "slopes", where)
        commands = _float_dataset(grp, "commands", where)
        _verify(slopes, grp["slopes"].attrs.get("sha256"), where, "slopes")
        _verify(commands, grp["commands"].attrs.get("sha256"), where, "commands")
        rate = _as_float(_attr(grp, "frame_rate_hz", where), where, "frame_rate_hz")
        freqs = np.atleast_1d(np.asarray(_attr(grp, "frequencies_hz", where)))
        if freqs.ndim != 1 or not np.issubdtype(freqs.dtype, np.number):
            raise BadMeasurement(f"{where}: 'frequencies_hz' must be a 1-D numeric array")
        if commands.shape[1] != len(modes) or freqs.size != len(modes):
            raise BadMeasurement(
                f"{where}: {len(modes)} probe_modes, {commands.shape[1]} command columns, "
                f"{freqs.size} frequencies_hz"
            )
        try:
            matrix, noise = demodulate(slopes, commands, rate, freqs.astype(float), per_probe=True)
        except BadMeasurement as exc:
            raise BadMeasurement(f"{where}: telemetry: {exc}") from exc
    else:
        raise BadMeasurement(
            f"{where}: missing dataset 'matrix' (or 'slopes' and 'commands' for telemetry)"
        )
    if matrix.shape[1] != len(modes):
        raise BadMeasurement(
            f"{where}: 'matrix' has {matrix.shape[1]} columns for {len(modes)} probe_modes"
        )
    return MeasuredInteraction(
        wfs, dm, modes, matrix, zenith, noise, source, sign_from_model=telemetry
    )


def write_measured(path: str | Path, measurements: Sequence[MeasuredInteraction]) -> Path:
    """Write ``measurements`` as HDF5 (layout in the module docstring), atomically."""
    p = Path(path)
    _check_writable(measurements, p)

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as fh:
            fh.attrs["format"] = FORMAT
            fh.attrs["version"] = VERSION
            for m in measurements:
                grp = fh.require_group(m.wfs).create_group(m.dm)
                a = np.asarray(m.matrix, dtype=float)
                ds = grp.create_dataset("matrix", data=a)
                ds.attrs["units"] = UNITS
                ds.attrs["sha256"] = array_sha256(a)
                grp.attrs["probe_modes"] = np.asarray(m.probe_modes, dtype=np.int64)
                grp.attrs["zenith_angle_deg"] = float(m.zenith_angle_deg)
                if m.noise_rms is not None:
                    noise = np.asarray(m.noise_rms, dtype=float)
                    grp.attrs["noise_rms"] = float(noise) if noise.ndim == 0 else noise

    return _atomic(p, write)


def write_telemetry(
    path: str | Path,
    wfs: str,
    dm: str,
    *,
    slopes: np.ndarray,
    commands: np.ndarray,
    frame_rate_hz: float,
    frequencies_hz: Sequence[float],
    probe_modes: Sequence[int],
    zenith_angle_deg: float,
) -> Path:
    """Write one pair's probe telemetry (layout in the module docstring), atomically:
    ``slopes`` (n_frames × n_slopes) [rad], ``commands`` (n_frames × n_probes) [m RMS of
    mode], one probe frequency [Hz] and one mode index per command column. The record is
    checked (:func:`~morfeo_calib.misregistration.demodulation.check_probe_frequencies`)
    before anything is written."""
    from morfeo_calib.misregistration.demodulation import check_probe_frequencies

    s = np.asarray(slopes, dtype=float)
    c = np.asarray(commands, dtype=float)
    f = check_probe_frequencies(s.shape[0], float(frame_rate_hz), frequencies_hz)
    modes = np.asarray(probe_modes, dtype=np.int64)
    if s.ndim != 2 or c.ndim != 2 or s.shape[0] != c.shape[0]:
        raise BadMeasurement(f"telemetry {wfs}/{dm}: slopes {s.shape} and commands {c.shape}")
    if not c.shape[1] == f.size == modes.size:
        raise BadMeasurement(
            f"telemetry {wfs}/{dm}: {c.shape[1]} command columns, {f.size} frequencies, "
            f"{modes.size} probe modes"
        )

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as fh:
            fh.attrs["format"] = FORMAT
            fh.attrs["version"] = VERSION
            grp = fh.create_group(f"{wfs}/{dm}")
            grp["slopes"] = s
            grp["commands"] = c
            grp["slopes"].attrs["sha256"] = array_sha256(s)
            grp["commands"].attrs["sha256"] = array_sha256(c)
            grp.attrs.update(
                frame_rate_hz=float(frame_rate_hz),
                frequencies_hz=f,
                probe_modes=modes,
                zenith_angle_deg=float(zenith_angle_deg),
            )

    return _atomic(Path(path), write)


def _atomic(p: Path, write) -> Path:
    """Run ``write(tmp)`` on a temporary file beside ``p``, fsync it, rename it to ``p``;
    nothing is left at ``p`` or beside it when ``write`` fails."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent or ".")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def _check_writable(measurements: Sequence[MeasuredInteraction], p: Path) -> None:
    seen = set()
    if not measurements:
        raise BadMeasurement(f"{p}: nothing to write")
    for m in measurements:
        where = f"{p}: pair {m.wfs}/{m.dm}"
        if not m.wfs or not m.dm or "/" in m.wfs + m.dm or "," in m.wfs + m.dm:
            raise BadMeasurement(f"{where}: WFS and DM names must be non-empty, without '/'")
        if m.pair in seen:
            raise BadMeasurement(f"{where}: pair written twice")
        seen.add(m.pair)
        a = np.asarray(m.matrix)
        if a.ndim != 2 or a.shape[1] != len(m.probe_modes):
            raise BadMeasurement(
                f"{where}: matrix shape {a.shape} for {len(m.probe_modes)} probe_modes"
            )
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise BadMeasurement(f"{where}: matrix dtype {a.dtype}, expected float")


# ----------------------------------------------------------------------------- FITS


def _read_fits(p: Path) -> list[MeasuredInteraction]:
    from morfeo_calib.fitsread import open_fits

    fits = _astropy_fits()
    out: list[MeasuredInteraction] = []
    with open_fits(p, BadMeasurement) as hdul:
        for i, hdu in enumerate(hdul):
            if not isinstance(hdu, fits.PrimaryHDU | fits.ImageHDU):
                continue
            if hdu.data is None and i == 0:
                continue  # empty primary
            h = hdu.header
            where = f"{p}: HDU {i}"
            for key in ("WFS", "DM", "PROBES", "ZENITH"):
                if key not in h:
                    raise BadMeasurement(f"{where}: missing header keyword {key!r}")
            wfs, dm = str(h["WFS"]).strip(), str(h["DM"]).strip()
            where = f"{p}: HDU {i} (pair {wfs}/{dm})"
            try:
                modes = tuple(int(s) for s in str(h["PROBES"]).split(","))
            except ValueError:
                raise BadMeasurement(
                    f"{where}: keyword 'PROBES' must be comma-separated integers, "
                    f"got {h['PROBES']!r}"
                ) from None
            modes = _as_modes(np.asarray(modes, dtype=np.int64), where, "PROBES")
            zenith = _as_float(h["ZENITH"], where, "ZENITH")
            noise = _as_float(h["NOISERMS"], where, "NOISERMS") if "NOISERMS" in h else None
            if "NOISEPRB" in h:
                try:
                    per = np.array([float(x) for x in str(h["NOISEPRB"]).split(",")])
                except ValueError:
                    raise BadMeasurement(
                        f"{where}: keyword 'NOISEPRB' must be comma-separated numbers"
                    ) from None
                noise = _noise(per, where, len(modes), "NOISEPRB")
            data = hdu.data
            if data is None or data.ndim != 2:
                shape = None if data is None else data.shape
                raise BadMeasurement(f"{where}: image shape {shape}, expected 2-D")
            if not np.issubdtype(data.dtype, np.number):
                raise BadMeasurement(f"{where}: image dtype {data.dtype}, expected float")
            if data.shape[0] != len(modes):
                raise BadMeasurement(
                    f"{where}: image has {data.shape[0]} rows (NAXIS2) for {len(modes)} PROBES"
                )
            matrix = np.array(data, dtype=float).T  # (n_probes, n_slopes) → (n_slopes, n_probes)
            _verify(matrix, h.get("SHA256"), where, "image")
            out.append(MeasuredInteraction(wfs, dm, modes, matrix, zenith, noise, str(p)))
    if not out:
        raise BadMeasurement(f"{p}: no image HDU with a measured interaction")
    return out


def write_measured_fits(path: str | Path, measurements: Sequence[MeasuredInteraction]) -> Path:
    """Write ``measurements`` as FITS: an empty primary, one image extension per pair
    (image = ``matrix.T``, layout in the module docstring), atomically."""
    fits = _astropy_fits()
    p = Path(path)
    _check_writable(measurements, p)
    hdus = [fits.PrimaryHDU()]
    hdus[0].header["ORIGIN"] = "morfeo_calib"
    hdus[0].header["FORMAT"] = (FORMAT, "file format")
    hdus[0].header["VERSION"] = (VERSION, "format version")
    for m in measurements:
        hdu = fits.ImageHDU(np.ascontiguousarray(np.asarray(m.matrix, dtype=float).T))
        hdu.header["EXTNAME"] = f"{m.wfs}/{m.dm}"
        hdu.header["WFS"] = m.wfs
        hdu.header["DM"] = m.dm
        hdu.header["PROBES"] = ",".join(str(int(j)) for j in m.probe_modes)
        hdu.header["ZENITH"] = (float(m.zenith_angle_deg), "zenith angle [deg]")
        hdu.header["BUNIT"] = (UNITS, "rad of slope per m RMS of mode")
        hdu.header["SHA256"] = array_sha256(np.asarray(m.matrix, dtype=float))
        if m.noise_rms is not None:
            noise = np.asarray(m.noise_rms, dtype=float)
            if noise.ndim == 0:
                hdu.header["NOISERMS"] = (float(noise), "noise per element [rad/m]")
            else:
                hdu.header["NOISEPRB"] = ",".join(repr(float(x)) for x in noise)
        hdus.append(hdu)
    return _atomic(p, lambda tmp: fits.HDUList(hdus).writeto(tmp, overwrite=True))
