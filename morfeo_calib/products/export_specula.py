"""Export of stored products in the FITS layouts SPECULA restores (the I/O edge).

SPECULA (the MORFEO team's end-to-end simulator) reads its calibration data as FITS
files through its own classes; this module writes ours in those layouts, under the
sub-folders of SPECULA's calibration manager, so that the output directory can serve as
a SPECULA ``root_dir``:

============================ ===================== ===========================================
our product (dataset)        file                  SPECULA class (``restore``)
============================ ===================== ===========================================
interaction ``dm/W/P/modal``  ``im/intmat_<k>_W_P``  ``Intmat`` (slopes × DM modes)
layer_interaction (``layer``) ``im/intmat_<k>_W_L``  ``Intmat`` (slopes × layer modes)
reconstructor ``R``           ``rec/recmat_<k>``     ``Recmat`` (layer modes × slopes)
projection ``P``              ``rec/projmat_<k>``    ``Recmat`` (DM modes × layer modes)
command_matrix ``Mc``         ``rec/cmdmat_<k>``     ``Recmat`` (C: DM modes × slopes)
polc ``D_DM``, ``H``          ``im/polc_intmat_<k>``, ``Intmat``, ``Recmat``; with its inputs in
                              ``rec/polc_hmat_<k>``  the store also ``rec/polc_recmat_<k>`` (R)
                                                     and ``rec/polc_projmat_<k>`` (Π·P), the
                                                     three files ``ModalrecImplicitPolc`` takes
temporal_filters ``L/num|den`` ``filter/iir_<k>_L``  ``IirFilterData`` (one filter per mode)
============================ ===================== ===========================================

(``<k>`` is the first 12 characters of the product key.) Every file has SPECULA's header
(``VERSION = 1``, ``NORMFACT``, …), our provenance (``MC_*`` keywords: product type,
key, configuration SHA-256, inputs, software and conventions versions, git commit,
creation time, source dataset, units) and FITS ``CHECKSUM``/``DATASUM`` on every HDU.
A ``manifest.json`` lists the files with their SPECULA class, source and SHA-256.

Conventions mapped (docs/specula.md has the derivation):

* **slopes**: per WFS, SPECULA stacks all x slopes then all y slopes, the valid
  subapertures in **column-major** order of the lenslet grid (ours: row-major), WFSs in
  the order of the matrix (configuration order); slopes are in units of **half the
  subaperture field of view** (SynIM's and SPECULA's SH normalisation:
  ``s_spec = s_rad / (fov/2)``), ours in radians;
* **commands and modes**: SPECULA phase and commands are in **nm**, ours in metres;
  SPECULA calibrates with a DM of ``sign = +1`` (the command is the OPD it adds) and
  closes the loop with ``sign = −1``: matrices keep our sign (``D_spec`` is the response
  to a command that adds OPD, as ``D_DM``); a closed loop driven by them uses
  ``DM.sign = −1`` and commands ``c_spec = −1e9 · m_ours``;
* hence ``D_spec = 1e-9 · D[perm] / (fov/2)``, ``R_spec = 1e9 · R[:, perm] · (fov/2)``,
  ``C_spec`` likewise from ``Mc``, ``P`` and ``H`` unchanged (dimensionless);
  SPECULA's implicit POLC ``modes = C s − H c`` then equals ``−1e9`` times our residual
  ``e = −Mc s − H m`` (:mod:`morfeo_calib.runner.loop`);
* **IIR filters**: our ``num``/``den`` are in increasing powers of z⁻¹ (``den[0] = 1``),
  SPECULA's in increasing powers of z: both are padded to one length ``N + 1`` and
  reversed. The gain ramp and the delay (``ho/delay_frames``) are not part of SPECULA's
  ``IirFilterData``: they go to the header (``MC_RAMP``; ``MC_DELAY`` the loop delay,
  ``MC_IIRDL = MC_DELAY − 1`` the ``IirFilter`` ``delay`` of a SPECULA parameter file,
  whose DM adds the other frame).

The maths (permutations, scalings, filter coefficients) are pure functions
(:func:`specula_slope_order`, :func:`intmat_to_specula`, :func:`recmat_to_specula`,
:func:`iir_to_specula`); :func:`export_specula` reads the store and writes the files,
all or nothing (a failed export leaves no file behind). astropy is needed (``fits``
extra); SPECULA itself is never imported.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morfeo_calib import CONVENTIONS_VERSION, __version__
from morfeo_calib.errors import MorfeoError
from morfeo_calib.products.product import Product

ARCSEC = math.pi / (180.0 * 3600.0)
NM = 1e-9
#: Version of the layout this module writes (in every primary header as ``MC_SPFMT``).
SPECULA_EXPORT_VERSION = 1
#: Product types :func:`export_specula` knows how to write.
EXPORTABLE = (
    "interaction",
    "layer_interaction",
    "reconstructor",
    "projection",
    "command_matrix",
    "polc",
    "temporal_filters",
)


class ExportError(MorfeoError):
    """A product cannot be exported (unknown type, missing geometry, bad shape); exit 2."""


# ------------------------------------------------------------------- pure mapping maths


#: Frames SPECULA's loop adds to a filter's ``delay``: the DM's ``out_layer:-1`` input
#: (the command of step k shapes the phase of step k + 1). Its CCD with ``dt`` equal to
#: the time step outputs, at step k, the intensity of step k (``CCD.trigger_code``).
SPECULA_DM_FEEDBACK_FRAMES = 1.0


@dataclass(frozen=True)
class WfsSlopes:
    """The slope geometry of one WFS: valid-subaperture mask and field of view.

    ``valid[i, j]``: lenslet row ``i`` (y), column ``j`` (x); ``fov_arcsec`` the
    subaperture field of view (SPECULA's ``subap_wanted_fov``).
    """

    name: str
    valid: np.ndarray
    fov_arcsec: float

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))

    @property
    def n_slopes(self) -> int:
        return 2 * self.n_valid

    @property
    def half_fov_rad(self) -> float:
        return 0.5 * self.fov_arcsec * ARCSEC


def specula_subaperture_order(valid: np.ndarray) -> np.ndarray:
    """Index into our (row-major) valid subapertures of each SPECULA (column-major) one.

    ``ours[order]`` lists the valid subapertures column by column (x index major, then
    y), SPECULA's order.
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2:
        raise ValueError(f"valid mask must be 2-D, got shape {valid.shape}")
    index = np.full(valid.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(np.count_nonzero(valid)))  # row-major numbering (ours)
    return index.T[valid.T]  # row-major over the transpose = column-major over the grid


def specula_slope_order(wfs: Sequence[WfsSlopes]) -> tuple[np.ndarray, np.ndarray]:
    """``(perm, half_fov)`` for a stacked slope vector of the WFSs ``wfs`` (in order).

    ``s_spec = s_ours[perm] / half_fov``: ``perm[k]`` is our slope index of SPECULA's
    slope ``k`` and ``half_fov[k]`` its WFS's half field of view [rad].
    """
    perms, scales, offset = [], [], 0
    for w in wfs:
        sub = specula_subaperture_order(w.valid)
        n = w.n_valid
        perms.append(np.concatenate([sub, n + sub]) + offset)
        scales.append(np.full(2 * n, w.half_fov_rad))
        offset += 2 * n
    if not perms:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate(perms), np.concatenate(scales)


def slopes_to_specula(s: np.ndarray, wfs: Sequence[WfsSlopes]) -> np.ndarray:
    """Our slope vector [rad] (first axis) in SPECULA's order and units (half FoV)."""
    perm, half = specula_slope_order(wfs)
    s = np.asarray(s, dtype=float)
    _check_len(s.shape[0], perm.size, "slope vector")
    return s[perm] / half.reshape((-1,) + (1,) * (s.ndim - 1))


def slopes_from_specula(s_spec: np.ndarray, wfs: Sequence[WfsSlopes]) -> np.ndarray:
    """Inverse of :func:`slopes_to_specula`."""
    perm, half = specula_slope_order(wfs)
    s_spec = np.asarray(s_spec, dtype=float)
    _check_len(s_spec.shape[0], perm.size, "slope vector")
    out = np.empty_like(s_spec)
    out[perm] = s_spec * half.reshape((-1,) + (1,) * (s_spec.ndim - 1))
    return out


def intmat_to_specula(d: np.ndarray, wfs: Sequence[WfsSlopes]) -> np.ndarray:
    """``D[slope, mode]`` [rad/m] → SPECULA's intmat [half-FoV/nm], rows reordered."""
    d = np.asarray(d, dtype=float)
    perm, half = specula_slope_order(wfs)
    _check_len(d.shape[0], perm.size, "interaction matrix rows")
    return d[perm, :] * (NM / half)[:, None]


def recmat_to_specula(r: np.ndarray, wfs: Sequence[WfsSlopes]) -> np.ndarray:
    """``R[mode, slope]`` [m/rad] → SPECULA's recmat [nm/half-FoV], columns reordered."""
    r = np.asarray(r, dtype=float)
    perm, half = specula_slope_order(wfs)
    _check_len(r.shape[1], perm.size, "reconstructor columns")
    return r[:, perm] * (half / NM)[None, :]


def iir_to_specula(
    num: np.ndarray, den: np.ndarray, n_modes: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Our filter (powers of z⁻¹, ``den[0] ≠ 0``) as SPECULA's ``(ordnum, ordden, num, den)``.

    SPECULA's coefficients are in increasing powers of z (``H(z) = Σ n_k z^k / Σ d_k
    z^k``): with ``N + 1`` the longer of the two lengths, ``n_k = b_{N−k}`` and ``d_k =
    a_{N−k}`` (both padded with zeros, ``den`` normalised to ``a_0 = 1``); the integrator
    ``[g] / [1, −1]`` becomes ``[0, g] / [−1, 1]``, SPECULA's
    ``IirFilterData.from_gain_and_ff``. One identical filter per mode (``n_modes`` rows).
    """
    b = np.atleast_1d(np.asarray(num, dtype=float))
    a = np.atleast_1d(np.asarray(den, dtype=float))
    if b.ndim != 1 or a.ndim != 1 or not b.size or not a.size or a[0] == 0.0:
        raise ValueError("num and den must be non-empty 1-D arrays with den[0] != 0")
    if n_modes < 1:
        raise ValueError(f"n_modes must be >= 1, got {n_modes}")
    b, a = b / a[0], a / a[0]
    n = max(b.size, a.size)
    bp = np.zeros(n)
    ap = np.zeros(n)
    bp[: b.size] = b
    ap[: a.size] = a
    nums = np.tile(bp[::-1], (n_modes, 1))
    dens = np.tile(ap[::-1], (n_modes, 1))
    order = np.full(n_modes, n, dtype=np.int64)
    return order, order.copy(), nums, dens


def _check_len(have: int, want: int, what: str) -> None:
    if have != want:
        raise ExportError(f"{what}: {have} slopes, the WFS geometry has {want}")


# ----------------------------------------------------------------------- FITS writing


def _fits():
    try:
        from astropy.io import fits
    except ImportError:  # pragma: no cover - the fits extra is a test dependency
        raise ExportError(
            "exporting to SPECULA needs astropy: install the 'fits' extra "
            "(pip install 'morfeo_calib[fits]')"
        ) from None
    return fits


def _provenance_header(prod: Product, dataset: str, units: str) -> dict:
    prov = prod.provenance or {}
    hdr = {
        "MC_SPFMT": (SPECULA_EXPORT_VERSION, "morfeo_calib SPECULA export layout version"),
        "MC_PROD": (prod.product, "morfeo_calib product type"),
        "MC_KEY": prod.key,  # 64 characters: no room for a comment
        "MC_CFGSH": prod.config_sha256,
        "MC_DSET": (dataset, "source dataset(s)"),
        "MC_UNITS": (units, "units of the data in this file"),
        "MC_SWVER": (str(prov.get("software_version", __version__)), "morfeo_calib version"),
        "MC_CONV": (
            str(prov.get("conventions_version", CONVENTIONS_VERSION)),
            "morfeo_calib conventions version",
        ),
        "MC_CREAT": (str(prov.get("created_utc", "")), "product creation time (UTC)"),
        "MC_GIT": str(prov.get("git_sha", "")),
        "MC_COND": (json.dumps(prod.conditions, sort_keys=True), "conditions (JSON)"),
        "MC_INPUT": (json.dumps(prod.inputs, sort_keys=True), "input product keys (JSON)"),
    }
    return hdr


#: FITS ``BUNIT`` (the FITS standard's unit string, which ``astropy.units`` parses with
#: ``format="fits"``) of each units text of the export: SPECULA's slopes are fractions of
#: the subaperture's half field of view, hence dimensionless; ``""`` is dimensionless.
FITS_UNITS = {
    "half-FoV slope per nm": "nm-1",
    "nm per half-FoV slope": "nm",
    "1 (nm per nm)": "",
    "1 (DM modes per DM mode)": "",
    "1 (coefficients in powers of z)": "",
}


def fits_unit(units: str) -> str:
    """The ``BUNIT`` of an export units text (:data:`FITS_UNITS`); ``ValueError`` for a
    text without one (a new export must declare its FITS unit)."""
    try:
        return FITS_UNITS[units]
    except KeyError:
        raise ValueError(f"no FITS unit declared for the export units {units!r}") from None


def _write_fits(path: Path, primary: Mapping, images: Sequence[tuple[str, np.ndarray]]) -> None:
    fits = _fits()
    units = primary.get("MC_UNITS")
    bunit = fits_unit(units[0] if isinstance(units, tuple) else str(units))
    hdu = fits.PrimaryHDU()
    for k, v in primary.items():
        if isinstance(v, tuple) and len(str(v[0])) + len(v[1]) > 62:
            v = v[0]  # a comment that does not fit on the card is left out
        hdu.header[k] = v
    hdul = fits.HDUList([hdu])
    for name, data in images:
        image = fits.ImageHDU(data=np.ascontiguousarray(data), name=name)
        image.header["BUNIT"] = (bunit, "physical unit of the array (FITS standard)")
        hdul.append(image)
    path.parent.mkdir(parents=True, exist_ok=True)
    hdul.writeto(path, checksum=True)


# ----------------------------------------------------------------- reading the store


def _wfs_specs(prod: Product) -> dict[str, dict]:
    wfs = prod.config_slice.get("wfs")
    if not isinstance(wfs, list):
        raise ExportError(
            f"{prod.product} {prod.key[:12]}: its configuration slice has no 'wfs' list "
            "(the slope geometry cannot be mapped)"
        )
    return {w["name"]: w for w in wfs}


def _valid_masks(store, prod: Product) -> dict[str, np.ndarray]:
    """``wfs/<name>/valid`` of ``prod`` or of the nearest input product holding them."""
    seen, todo = set(), [prod]
    while todo:
        p = todo.pop(0)
        masks = {
            n.split("/")[1]: np.asarray(d.data, dtype=bool)
            for n, d in p.datasets.items()
            if n.startswith("wfs/") and n.endswith("/valid") and n.count("/") == 2
        }
        if masks:
            return masks
        for key in p.inputs.values():
            if key not in seen and store.has(key):
                seen.add(key)
                todo.append(store.read(key))
    raise ExportError(
        f"{prod.product} {prod.key[:12]}: no valid-subaperture masks among its inputs in "
        "the store (export needs the interaction or layer_interaction it was built from)"
    )


def slope_geometry(store, prod: Product, n_cols: int) -> list[WfsSlopes]:
    """The slope geometry of the ``n_cols`` slopes of a reconstructor-like product.

    WFSs: ``metadata['wfs']`` when the product lists them, else the LGS WFSs of its
    configuration slice, in order; masks from the nearest input holding them.
    """
    specs = _wfs_specs(prod)
    names = prod.metadata.get("wfs")
    if not isinstance(names, list):
        names = [w["name"] for w in specs.values() if w.get("kind") == "lgs"]
    masks = _valid_masks(store, prod)
    out = []
    for n in names:
        if n not in masks or n not in specs:
            raise ExportError(f"{prod.product} {prod.key[:12]}: no geometry for WFS {n!r}")
        out.append(WfsSlopes(n, masks[n], float(specs[n]["fov_arcsec"])))
    total = sum(w.n_slopes for w in out)
    if total != n_cols:
        raise ExportError(
            f"{prod.product} {prod.key[:12]}: {n_cols} slope columns but the WFSs "
            f"{names} have {total} slopes"
        )
    return out


@dataclass(frozen=True)
class ExportedFile:
    """One written file: path relative to the export directory, SPECULA class, source."""

    path: str
    specula_class: str
    product: str
    key: str
    dataset: str
    shape: tuple[int, ...]
    sha256: str = ""

    def to_json(self) -> dict:
        return {
            "path": self.path,
            "specula_class": self.specula_class,
            "product": self.product,
            "key": self.key,
            "dataset": self.dataset,
            "shape": list(self.shape),
            "sha256": self.sha256,
        }


class _Writer:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.files: list[ExportedFile] = []

    def _add(self, rel, cls, prod, dataset, primary, images, shape) -> None:
        if any(f.path == rel for f in self.files):
            return  # the same product named twice
        _write_fits(self.tmp / rel, primary, images)
        self.files.append(ExportedFile(rel, cls, prod.product, prod.key, dataset, shape))

    def intmat(self, rel, prod, dataset, d_spec, extra=None) -> None:
        hdr = {"VERSION": 1, "PUP_TAG": "", "SA_TAG": "", "NORMFACT": 0.0}
        hdr.update(_provenance_header(prod, dataset, "half-FoV slope per nm"))
        hdr.update(extra or {})
        self._add(rel, "Intmat", prod, dataset, hdr, [("INTMAT", d_spec)], d_spec.shape)

    def recmat(self, rel, prod, dataset, r_spec, units, extra=None) -> None:
        hdr = {"VERSION": 1, "NORMFACT": 0.0}
        hdr.update(_provenance_header(prod, dataset, units))
        hdr.update(extra or {})
        self._add(rel, "Recmat", prod, dataset, hdr, [("RECMAT", r_spec)], r_spec.shape)

    def iir(self, rel, prod, dataset, coeffs, extra=None) -> None:
        ordnum, ordden, num, den = coeffs
        hdr = {"VERSION": 1}
        hdr.update(_provenance_header(prod, dataset, "1 (coefficients in powers of z)"))
        hdr.update(extra or {})
        images = [("ORDNUM", ordnum), ("ORDDEN", ordden), ("NUM", num), ("DEN", den)]
        self._add(rel, "IirFilterData", prod, dataset, hdr, images, num.shape)


def _slope_header(wfs: Sequence[WfsSlopes]) -> dict:
    return {
        "MC_SLORD": ("x then y per WFS, subaps column-major", "slope order"),
        "MC_WFS": (",".join(w.name for w in wfs), "WFSs of the slope axis, in order"),
        "MC_FOV": (",".join(f"{w.fov_arcsec:g}" for w in wfs), "subap FoV per WFS [arcsec]"),
    }


def _export_interaction(w: _Writer, store, prod: Product) -> None:
    specs = _wfs_specs(prod)
    masks = _valid_masks(store, prod)
    group = "dm" if prod.product == "interaction" else "layer"
    tag = prod.key[:12]
    n = 0
    for name, ds in sorted(prod.datasets.items()):
        parts = name.split("/")
        if len(parts) != 4 or parts[0] != group or parts[3] != "modal":
            continue
        wfs_name, plane = parts[1], parts[2]
        if wfs_name not in specs or wfs_name not in masks:
            raise ExportError(f"{prod.product} {tag}: no geometry for WFS {wfs_name!r}")
        geo = [WfsSlopes(wfs_name, masks[wfs_name], float(specs[wfs_name]["fov_arcsec"]))]
        d = intmat_to_specula(ds.data, geo)
        w.intmat(f"im/intmat_{tag}_{wfs_name}_{plane}.fits", prod, name, d, _slope_header(geo))
        n += 1
    if n == 0:
        raise ExportError(f"{prod.product} {tag}: no '{group}/<WFS>/<plane>/modal' blocks")


def _export_polc(w: _Writer, store, prod: Product) -> None:
    tag = prod.key[:12]
    d = np.asarray(prod.datasets["D_DM"].data, dtype=float)
    h = np.asarray(prod.datasets["H"].data, dtype=float)
    geo = slope_geometry(store, prod, d.shape[0])
    w.intmat(
        f"im/polc_intmat_{tag}.fits", prod, "D_DM", intmat_to_specula(d, geo), _slope_header(geo)
    )
    w.recmat(f"rec/polc_hmat_{tag}.fits", prod, "H", h, "1 (DM modes per DM mode)")
    factors = _polc_factor_keys(store, prod)
    rk, pk = factors.get("reconstructor"), factors.get("projection")
    if rk and pk and store.has(rk) and store.has(pk):
        r = np.asarray(store.read(rk).datasets["R"].data, dtype=float)
        p = np.asarray(store.read(pk).datasets["P"].data, dtype=float)
        vk = factors.get("virtual_to_physical")
        if vk and store.has(vk):
            p = _pi_blockdiag(store.read(vk), prod) @ p
        w.recmat(
            f"rec/polc_recmat_{tag}.fits",
            prod,
            f"R of {rk[:12]}",
            recmat_to_specula(r, geo),
            "nm per half-FoV slope",
            _slope_header(geo),
        )
        w.recmat(f"rec/polc_projmat_{tag}.fits", prod, f"Pi*P of {pk[:12]}", p, "1 (nm per nm)")


def _polc_factor_keys(store, prod: Product) -> dict[str, str]:
    """The keys of ``R``, ``P`` and ``Π`` behind a ``polc`` product: its own inputs, or
    those of the command matrix it is built from (``H = I − Mc D_DM``)."""
    names = ("reconstructor", "projection", "virtual_to_physical")
    keys = {n: prod.inputs[n] for n in names if n in prod.inputs}
    ck = prod.inputs.get("command_matrix")
    if ck and store.has(ck):
        cm = store.entry(ck).inputs
        keys.update({n: cm[n] for n in names if n in cm and n not in keys})
    return keys


def _pi_blockdiag(v2p: Product, prod: Product) -> np.ndarray:
    """Π_misreg as one block-diagonal matrix over the DMs of ``prod`` (config order)."""
    dms = [d["name"] for d in prod.config_slice.get("dms", [])]
    blocks = []
    for name in dms:
        cand = [n for n in v2p.datasets if n.split("/")[0] == name]
        if len(cand) != 1:
            raise ExportError(f"virtual_to_physical {v2p.key[:12]}: no single Π for DM {name!r}")
        blocks.append(np.asarray(v2p.datasets[cand[0]].data, dtype=float))
    import scipy.linalg as sla

    return sla.block_diag(*blocks)


def _export_filters(w: _Writer, prod: Product, n_modes: Mapping[str, int]) -> None:
    tag = prod.key[:12]
    loops = sorted({n.split("/")[0] for n in prod.datasets if n.endswith("/num")})
    if not loops:
        raise ExportError(f"temporal_filters {tag}: no '<loop>/num' datasets")
    for loop in loops:
        num = prod.datasets[f"{loop}/num"].data
        den = prod.datasets[f"{loop}/den"].data
        n = int(n_modes.get(loop, 1))
        extra: dict[str, tuple[float, str]] = {"MC_NMODE": (n, "identical filters, one per mode")}
        if f"{loop}/delay_frames" in prod.datasets:
            total = float(prod.datasets[f"{loop}/delay_frames"].data)
            extra["MC_DELAY"] = (total, "loop delay [frames]: plant z^-MC_DELAY")
            # SPECULA's DM adds one frame (out_layer:-1) to its IirFilter's 'delay'
            extra["MC_IIRDL"] = (
                max(0.0, total - SPECULA_DM_FEEDBACK_FRAMES),
                "IirFilter 'delay' [frames] (its DM adds 1)",
            )
        if f"{loop}/rate_hz" in prod.datasets:
            extra["MC_RATE"] = (float(prod.datasets[f"{loop}/rate_hz"].data), "loop rate [Hz]")
        if f"{loop}/gain_ramp" in prod.datasets:
            extra["MC_RAMP"] = (
                int(prod.datasets[f"{loop}/gain_ramp"].data.size),
                "closing gain ramp [frames], not in the file",
            )
        coeffs = iir_to_specula(num, den, n)
        w.iir(f"filter/iir_{tag}_{loop}.fits", prod, f"{loop}/num,{loop}/den", coeffs, extra)


def _previous_manifest(out: Path) -> list[dict]:
    """The file entries of an earlier export into ``out`` (kept when still present)."""
    try:
        doc = json.loads((out / "manifest.json").read_text())
        files = doc.get("files", []) if doc.get("format") == "specula" else []
        return [f for f in files if isinstance(f, dict) and isinstance(f.get("path"), str)]
    except (OSError, ValueError, AttributeError):
        return []


def export_specula(
    store,
    keys: Iterable[str],
    out_dir: str | os.PathLike,
    *,
    n_modes: Mapping[str, int] | None = None,
) -> list[ExportedFile]:
    """Write the products ``keys`` (keys or unique prefixes in ``store``) under ``out_dir``.

    ``n_modes``: number of modes (identical filters) per temporal-filter loop; the HO
    loop defaults to the DM modes of an exported ``command_matrix`` or ``polc``, other
    loops to 1. Files go to ``out_dir/im``, ``out_dir/rec`` and ``out_dir/filter``
    (SPECULA's calibration sub-folders) with ``out_dir/manifest.json``; an existing file
    is replaced. Nothing is written unless every product exports (files are made in a
    temporary folder inside ``out_dir`` and moved at the end).
    """
    out = Path(out_dir)
    entries = [store.resolve(k) for k in keys]
    if not entries:
        raise ExportError("no product keys given")
    for e in entries:
        if e.product not in EXPORTABLE:
            raise ExportError(
                f"{e.product} {e.key[:12]}: cannot be exported to SPECULA "
                f"(exportable: {', '.join(EXPORTABLE)})"
            )
    products = [store.read(e.key) for e in entries]
    modes = dict(n_modes or {})
    if "ho" not in modes:
        for p in products:
            if p.product == "command_matrix":
                modes["ho"] = int(p.datasets["Mc"].shape[0])
            elif p.product == "polc":
                modes["ho"] = int(p.datasets["H"].shape[0])
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".specula-export-", dir=out))
    except OSError as exc:
        raise ExportError(f"--out {out}: cannot write there ({exc.strerror})") from None
    try:
        w = _Writer(tmp)
        for p in products:
            tag = p.key[:12]
            if p.product in ("interaction", "layer_interaction"):
                _export_interaction(w, store, p)
            elif p.product == "reconstructor":
                r = np.asarray(p.datasets["R"].data, dtype=float)
                geo = slope_geometry(store, p, r.shape[1])
                w.recmat(
                    f"rec/recmat_{tag}.fits",
                    p,
                    "R",
                    recmat_to_specula(r, geo),
                    "nm per half-FoV slope",
                    _slope_header(geo),
                )
            elif p.product == "command_matrix":
                mc = np.asarray(p.datasets["Mc"].data, dtype=float)
                geo = slope_geometry(store, p, mc.shape[1])
                w.recmat(
                    f"rec/cmdmat_{tag}.fits",
                    p,
                    "Mc",
                    recmat_to_specula(mc, geo),
                    "nm per half-FoV slope",
                    _slope_header(geo),
                )
            elif p.product == "projection":
                w.recmat(
                    f"rec/projmat_{tag}.fits",
                    p,
                    "P",
                    np.asarray(p.datasets["P"].data),
                    "1 (nm per nm)",
                )
            elif p.product == "polc":
                _export_polc(w, store, p)
            elif p.product == "temporal_filters":
                _export_filters(w, p, modes)
        files = []
        for f in w.files:
            digest = hashlib.sha256((tmp / f.path).read_bytes()).hexdigest()
            files.append(ExportedFile(**{**f.__dict__, "sha256": digest}))
        old = _previous_manifest(out)
        written = {f.path for f in files}
        kept = [f for f in old if f.get("path") not in written and (out / f["path"]).is_file()]
        manifest = {
            "format": "specula",
            "layout_version": SPECULA_EXPORT_VERSION,
            "software_version": __version__,
            "conventions_version": CONVENTIONS_VERSION,
            "mapping": "docs/specula.md",
            "files": kept + [f.to_json() for f in files],
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
        for f in files:
            dest = out / f.path
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / f.path, dest)
        os.replace(tmp / "manifest.json", out / "manifest.json")
        return files
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
