"""Reading and writing measured subaperture flux maps (HDF5).

Layout (h5py; root attributes ``format = "morfeo_calib.subaperture_flux"``,
``version = 1``): one group ``/<wfs>`` per WFS holding

* ``flux`` — (n_subap, n_subap) float: the flux of every lenslet, lit or not (row ``i``
  along the lenslet axis v, column ``j`` along u; the slope ordering's grid), in any unit
  (attribute ``units``, e.g. ``"e-/frame"``): the fit has a free flux scale;
* ``flux_std`` — (n_subap, n_subap) float > 0: the 1σ noise of each value, same unit
  (e.g. ``√(N + n_pix·RON²)/√frames`` for a mean over frames).

Each dataset carries the SHA-256 of its array (little-endian float64, C order) as the
attribute ``sha256``; the reader recomputes it and refuses a map that no longer matches
(exit 3, :class:`~morfeo_calib.errors.ProductIntegrityError`), naming the WFS and the
dataset. A dataset without the attribute (another writer) is read unchecked. A file HDF5
cannot read — truncated, or with corrupted internal structures — is an integrity error
as well (exit 3), naming the file. Every other problem — not HDF5, wrong format, a
``version`` that is not the integer :data:`VERSION` (a string, 1.7, 2), a missing
dataset, a wrong shape or dtype, non-finite values, a non-positive 1σ — raises
:class:`~morfeo_calib.pupil.fit.BadFlux` (exit 2) naming the file, the WFS and the
field. :func:`write_flux` writes atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.misregistration.measured_io import _atomic, array_sha256
from morfeo_calib.pupil.fit import BadFlux, FluxMap

FORMAT = "morfeo_calib.subaperture_flux"
VERSION = 1
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
DATASETS = ("flux", "flux_std")


def _str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def check_version(value, where: str) -> None:
    """Refuse (:class:`BadFlux`) a ``version`` attribute other than the integer
    :data:`VERSION`: missing, not a number, not an integer (1.7) or another version."""
    a = np.asarray(value) if value is not None else None
    ok = (
        a is not None
        and a.size == 1
        and a.dtype.kind in "iuf"
        and np.isfinite(float(a.reshape(())))
        and float(a.reshape(())) == VERSION
    )
    if not ok:
        raise BadFlux(
            f"{where}: attribute 'version' is {value!r}, expected {VERSION} (the only version "
            "this reader knows)"
        )


def read_flux(path: str | Path) -> list[FluxMap]:
    """Every WFS's flux map in the file (module docstring)."""
    p = Path(path)
    try:
        return _read(p)
    except OSError as exc:  # HDF5 could not read the file's structures
        raise ProductIntegrityError(
            f"{p}: corrupt or truncated HDF5 file, cannot be read ({exc})"
        ) from None


def _read(p: Path) -> list[FluxMap]:
    try:
        with open(p, "rb") as fh:
            head = fh.read(len(HDF5_MAGIC))
    except OSError as exc:
        raise BadFlux(f"{p}: cannot read ({exc.strerror or exc})") from exc
    if head != HDF5_MAGIC:
        raise BadFlux(f"{p}: not an HDF5 file")
    out = []
    try:
        fh = h5py.File(p, "r")
    except OSError as exc:  # an HDF5 file, truncated or corrupt: the file's fault
        raise ProductIntegrityError(
            f"{p}: corrupt or truncated HDF5 file, cannot be read ({exc})"
        ) from None
    with fh as f:
        fmt = f.attrs.get("format")
        if fmt is None or _str(fmt) != FORMAT:
            raise BadFlux(f"{p}: attribute 'format' is {fmt!r}, expected {FORMAT!r}")
        check_version(f.attrs.get("version"), str(p))
        if not len(f.keys()):
            raise BadFlux(f"{p}: no WFS group")
        for name in sorted(f.keys()):
            grp = f[name]
            where = f"{p}: /{name}"
            if not isinstance(grp, h5py.Group):
                raise BadFlux(f"{where}: not a group (one group per WFS)")
            arrays = {}
            for key in DATASETS:
                if key not in grp:
                    raise BadFlux(f"{where}: missing dataset {key!r}")
                ds = grp[key]
                if not isinstance(ds, h5py.Dataset) or ds.dtype.kind not in "fiu":
                    raise BadFlux(f"{where}/{key}: must be a real numeric dataset")
                a = np.asarray(ds[()], dtype=float)
                if a.ndim != 2 or a.shape[0] != a.shape[1]:
                    raise BadFlux(f"{where}/{key}: shape {a.shape}, expected (n_subap, n_subap)")
                stored = ds.attrs.get("sha256")
                if stored is not None and array_sha256(a) != _str(stored):
                    raise ProductIntegrityError(
                        f"{where}/{key}: checksum mismatch: the map was altered after it "
                        "was written (corrupted file?)"
                    )
                arrays[key] = a
            if arrays["flux"].shape != arrays["flux_std"].shape:
                raise BadFlux(f"{where}: flux and flux_std have different shapes")
            m = FluxMap(name, arrays["flux"], arrays["flux_std"], source=str(p))
            try:
                m.check(arrays["flux"].shape[0])
            except BadFlux as exc:
                raise BadFlux(f"{p}: {exc}") from None
            out.append(m)
    return out


def write_flux(path: str | Path, maps: Sequence[FluxMap], units: str = "e-/frame") -> Path:
    """Write ``maps`` in the layout above (atomic: nothing is left on failure)."""
    p = Path(path)
    names = [m.wfs for m in maps]
    if not maps or len(set(names)) != len(names):
        raise BadFlux(f"{p}: need one flux map per WFS, got {names}")

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            for m in maps:
                grp = f.create_group(m.wfs)
                for key, a in (("flux", m.flux), ("flux_std", m.std)):
                    arr = np.ascontiguousarray(a, dtype="<f8")
                    ds = grp.create_dataset(key, data=arr)
                    ds.attrs["sha256"] = array_sha256(arr)
                    ds.attrs["units"] = units

    return _atomic(p, write)
