"""A measured LGS-path NCPA table (HDF5 or FITS) as the source of the ``ncpa_lut``.

Both formats carry the same five fields (recognised by the file's first bytes: the HDF5
signature ``\\x89HDF\\r\\n\\x1a\\n`` or FITS ``SIMPLE  =``, whatever the file's suffix)::

    elevation_deg      (n_el,)                      deg, increasing
    derotation_deg     (n_rot,)                     deg, 0, step, …, 360 − step
    sodium_altitude_m  (n_na,)                      m, increasing
    noll               (k,)                         Noll indices ≥ 5 of the measured modes
    coefficients       (n_el, n_rot, n_na, k)       m RMS, pupil-plane Zernike coefficients

**HDF5**: one root dataset per field, named as above; a dataset's optional ``units``
attribute, when present, must be convertible to the field's unit (``km`` for the
sodium altitude, ``nm`` for the coefficients are converted to SI).

**FITS**: one image HDU per field, found by ``EXTNAME`` (case-insensitive; the primary
HDU may hold one of them, ``EXTNAME`` included): ``ELEVATION``, ``DEROTATION``,
``SODIUM_ALTITUDE``, ``NOLL`` (integers) and ``COEFFICIENTS``. Each of the four physical
ones must state its unit in the ``BUNIT`` keyword (``deg`` for the angles, ``m`` or
``km`` for the sodium altitude, ``m`` or ``nm`` for the coefficients; any unit
astropy converts to those); ``NOLL`` is dimensionless. The coefficients image has
``NAXIS1 = k``, ``NAXIS2 = n_na``, ``NAXIS3 = n_rot``, ``NAXIS4 = n_el``: numpy shape
``(n_el, n_rot, n_na, k)`` as astropy reads it, the HDF5 dataset's shape.
:func:`write_lgs_table_fits` writes that layout.

Refused, naming the file, the HDU or dataset and the field (:class:`MeasuredTableError`,
exit 2, nothing built): a missing file or field, a missing or wrong unit, non-finite
values, an axis that does not increase strictly (or derotations that are not
``0, step, …``), coefficients whose shape is not axes × noll, Noll indices repeated or
outside the LUT basis.

The file is pinned by its SHA-256 in the configuration (``ncpa.lgs_table_sha256``): the
``ncpa_lut`` key then follows the file's content, and a changed file is refused instead
of being silently mixed with products built from the old one. The table's axes replace
the configured nodes (the margins stay the configuration's); its modes are placed in the
LUT basis (Noll 5 … ``basis_max_noll``), the others set to zero.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from morfeo_calib.errors import MorfeoError
from morfeo_calib.ncpa.axes import LUTAxes

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
FITS_MAGIC = b"SIMPLE  ="

#: field -> (FITS EXTNAME, SI unit or None for a dimensionless field)
FIELDS = {
    "elevation_deg": ("ELEVATION", "deg"),
    "derotation_deg": ("DEROTATION", "deg"),
    "sodium_altitude_m": ("SODIUM_ALTITUDE", "m"),
    "noll": ("NOLL", None),
    "coefficients": ("COEFFICIENTS", "m"),
}


class MeasuredTableError(MorfeoError):
    """A measured NCPA table that cannot be used (missing, changed, malformed)."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def table_format(path: Path, where: str) -> str:
    """``"hdf5"`` or ``"fits"`` from the first bytes of ``path`` (module docstring)."""
    with open(path, "rb") as fh:
        head = fh.read(len(HDF5_MAGIC) + 1)
    if head.startswith(HDF5_MAGIC):
        return "hdf5"
    if head.startswith(FITS_MAGIC):
        return "fits"
    raise MeasuredTableError(f"{where}: neither HDF5 nor FITS (first bytes {head[:9]!r})")


def _to_unit(values: np.ndarray, unit: str | None, target: str | None, where: str):
    """``values`` given in ``unit`` expressed in ``target`` (astropy units)."""
    if target is None:
        return values
    from astropy import units as u

    try:
        factor = u.Unit((unit or "").strip()).to(u.Unit(target))
    except (ValueError, TypeError, u.UnitsError) as exc:
        raise MeasuredTableError(
            f"{where}: unit {unit!r} is not convertible to {target!r} ({exc})"
        ) from None
    return values * factor if factor != 1.0 else values


def _read_hdf5(p: Path, where: str) -> dict[str, np.ndarray]:
    import h5py

    out = {}
    try:
        with h5py.File(p, "r") as f:
            missing = [n for n in FIELDS if n not in f]
            if missing:
                raise MeasuredTableError(f"{where}: missing dataset(s) {missing}")
            for name, (_, unit) in FIELDS.items():
                v = np.asarray(f[name][()])
                given = f[name].attrs.get("units")
                if isinstance(given, bytes):
                    given = given.decode()
                if given is not None and unit is not None:
                    v = _to_unit(np.asarray(v, dtype=float), str(given), unit, f"{where}: /{name}")
                out[name] = v
    except OSError as exc:
        raise MeasuredTableError(f"{where}: unreadable ({exc})") from None
    return out


def _read_fits(p: Path, where: str) -> dict[str, np.ndarray]:
    from astropy.io import fits

    from morfeo_calib.fitsread import open_fits

    out = {}
    with open_fits(p, MeasuredTableError, where) as hdul:
        hdus: dict[str, tuple[int, Any]] = {}
        for i, hdu in enumerate(hdul):
            name = str(hdu.header.get("EXTNAME", "")).strip().upper()
            if name and isinstance(hdu, fits.PrimaryHDU | fits.ImageHDU):
                hdus.setdefault(name, (i, hdu))
        missing = [ext for ext, _ in FIELDS.values() if ext not in hdus]
        if missing:
            raise MeasuredTableError(f"{where}: missing image HDU(s) EXTNAME {missing}")
        for field, (ext, unit) in FIELDS.items():
            i, hdu = hdus[ext]
            at = f"{where}: HDU {i} ({ext}, {field})"
            if hdu.data is None:
                raise MeasuredTableError(f"{at}: no data")
            v = np.asarray(hdu.data)
            if v.dtype.kind not in "fiu":
                raise MeasuredTableError(f"{at}: dtype {v.dtype}, expected numbers")
            v = v.astype(v.dtype.newbyteorder("="))
            if unit is not None:
                if "BUNIT" not in hdu.header or not str(hdu.header["BUNIT"]).strip():
                    raise MeasuredTableError(
                        f"{at}: header keyword BUNIT missing (the unit, convertible to {unit!r})"
                    )
                v = _to_unit(np.asarray(v, dtype=float), str(hdu.header["BUNIT"]), unit, at)
            out[field] = v
    return out


def read_lgs_table(ncpa, basis) -> tuple[LUTAxes, np.ndarray]:
    """(axes, coefficients on ``basis``) of ``ncpa.lgs_table_path`` (module docstring)."""
    p = Path(ncpa.lgs_table_path)
    where = f"ncpa.lgs_table_path {p}"
    if not p.is_file():
        raise MeasuredTableError(f"{where}: no such file")
    sha = file_sha256(p)
    if sha != ncpa.lgs_table_sha256:
        raise MeasuredTableError(
            f"{where}: SHA-256 {sha} differs from ncpa.lgs_table_sha256 {ncpa.lgs_table_sha256}"
        )
    d = _read_fits(p, where) if table_format(p, where) == "fits" else _read_hdf5(p, where)
    return table_on_basis(d, basis, ncpa, where)


def table_on_basis(d: dict, basis, ncpa, where: str) -> tuple[LUTAxes, np.ndarray]:
    """The checks of the module docstring on the SI fields ``d``; (axes, coefficients on
    ``basis``)."""
    raw = np.asarray(d["noll"])
    if raw.dtype.kind not in "iu" and not (
        raw.dtype.kind == "f" and np.all(np.isfinite(raw)) and np.all(raw == np.round(raw))
    ):
        raise MeasuredTableError(f"{where}: noll must be integers (got {raw.tolist()})")
    noll = [int(j) for j in np.ravel(raw)]
    bad = [j for j in noll if j not in basis]
    if bad or len(set(noll)) != len(noll):
        raise MeasuredTableError(
            f"{where}: noll {noll} must be distinct and within the LUT basis {basis[0]}…{basis[-1]}"
        )
    try:
        axes = LUTAxes(
            d["elevation_deg"],
            d["derotation_deg"],
            d["sodium_altitude_m"],
            float(ncpa.elevation_margin_deg),
            float(ncpa.sodium_margin_m),
        )
    except ValueError as exc:
        raise MeasuredTableError(f"{where}: {exc}") from None
    c = np.asarray(d["coefficients"], dtype=float)
    if c.shape != axes.shape + (len(noll),):
        raise MeasuredTableError(
            f"{where}: coefficients of shape {c.shape}, axes × noll {axes.shape + (len(noll),)}"
        )
    if not np.all(np.isfinite(c)):
        bad_n = int(c.size - np.count_nonzero(np.isfinite(c)))
        raise MeasuredTableError(f"{where}: coefficients hold non-finite values ({bad_n})")
    out = np.zeros(axes.shape + (len(basis),))
    for i, j in enumerate(noll):
        out[..., list(basis).index(j)] = c[..., i]
    return axes, out


def write_lgs_table_fits(
    path: str | Path,
    elevation_deg,
    derotation_deg,
    sodium_altitude_m,
    noll,
    coefficients,
) -> Path:
    """Write a measured table in the FITS layout of the module docstring (SI units, an
    empty primary HDU, one image extension per field), atomically."""
    from astropy.io import fits

    from morfeo_calib.misregistration.measured_io import _atomic

    values = {
        "elevation_deg": np.asarray(elevation_deg, dtype=float),
        "derotation_deg": np.asarray(derotation_deg, dtype=float),
        "sodium_altitude_m": np.asarray(sodium_altitude_m, dtype=float),
        "noll": np.asarray(noll, dtype=np.int32),
        "coefficients": np.asarray(coefficients, dtype=float),
    }
    hdus = [fits.PrimaryHDU()]
    hdus[0].header["ORIGIN"] = "morfeo_calib"
    hdus[0].header["CONTENT"] = ("LGS-path NCPA table", "docs/ncpa.md")
    for field, (ext, unit) in FIELDS.items():
        hdu = fits.ImageHDU(np.ascontiguousarray(values[field]), name=ext)
        if unit is not None:
            hdu.header["BUNIT"] = unit
        hdus.append(hdu)
    p = Path(path)
    return _atomic(p, lambda tmp: fits.HDUList(hdus).writeto(tmp, overwrite=True))
