"""A measured LGS-path NCPA table (HDF5) as the source of the ``ncpa_lut``.

Layout (SI)::

    /elevation_deg      (n_el,)                      deg, increasing
    /derotation_deg     (n_rot,)                     deg, 0, step, …, 360 − step
    /sodium_altitude_m  (n_na,)                      m, increasing
    /noll               (k,)                         Noll indices ≥ 5 of the measured modes
    /coefficients       (n_el, n_rot, n_na, k)       m RMS, pupil-plane Zernike coefficients

The file is pinned by its SHA-256 in the configuration (``ncpa.lgs_table_sha256``): the
``ncpa_lut`` key then follows the file's content, and a changed file is refused instead
of being silently mixed with products built from the old one. The table's axes replace
the configured nodes (the margins stay the configuration's); its modes are placed in the
LUT basis (Noll 5 … ``basis_max_noll``), the others set to zero.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from morfeo_calib.errors import MorfeoError
from morfeo_calib.ncpa.axes import LUTAxes


class MeasuredTableError(MorfeoError):
    """A measured NCPA table that cannot be used (missing, changed, malformed)."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_lgs_table(ncpa, basis) -> tuple[LUTAxes, np.ndarray]:
    """(axes, coefficients on ``basis``) of ``ncpa.lgs_table_path`` (module docstring)."""
    import h5py

    p = Path(ncpa.lgs_table_path)
    where = f"ncpa.lgs_table_path {p}"
    if not p.is_file():
        raise MeasuredTableError(f"{where}: no such file")
    sha = file_sha256(p)
    if sha != ncpa.lgs_table_sha256:
        raise MeasuredTableError(
            f"{where}: SHA-256 {sha} differs from ncpa.lgs_table_sha256 {ncpa.lgs_table_sha256}"
        )
    names = ("elevation_deg", "derotation_deg", "sodium_altitude_m", "noll", "coefficients")
    try:
        with h5py.File(p, "r") as f:
            missing = [n for n in names if n not in f]
            if missing:
                raise MeasuredTableError(f"{where}: missing dataset(s) {missing}")
            d = {n: np.asarray(f[n][()]) for n in names}
    except OSError as exc:
        raise MeasuredTableError(f"{where}: unreadable ({exc})") from None
    noll = [int(j) for j in np.ravel(d["noll"])]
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
        raise MeasuredTableError(f"{where}: coefficients hold non-finite values")
    out = np.zeros(axes.shape + (len(basis),))
    for i, j in enumerate(noll):
        out[..., list(basis).index(j)] = c[..., i]
    return axes, out
