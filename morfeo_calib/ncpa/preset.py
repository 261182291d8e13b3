"""The truth-sensing preset of one observing condition (seed Sec. "Truth Sensing", step 1).

For an elevation, derotation angle and sodium mean altitude the preset holds

* the LGS-path NCPA from the LUT (:class:`~morfeo_calib.ncpa.lut.NCPALut`, interpolated):
  its Zernike coefficients, the **slope offsets** ``s_w = G_w·c`` [rad] of every LGS WFS
  and the HO **modal offsets** [m, DM modes stacked in configuration order]: the seed's
  "modal deformation induced by the modeled/calibrated LGS NCPA", ``r = Mc·s`` with the
  command matrix ``Mc`` of the preset's elevation when one is given (with the POLC law
  the HO loop then settles on ``m = r − Mc·s = 0``: the LGS-path NCPA leaves the science
  path untouched), else the LUT's pupil-DM fit ``r = M·c`` (``modal_offsets_from``);
* the **Ref offsets**: the differential NCPA of each Ref NGS at its position in the relay
  frame (sky position rotated by the asterism rotation) as Zernike coefficients and as
  slope offsets [rad] of its Ref WFS (:mod:`morfeo_calib.ncpa.model`);

with the LUT's key and version, the interpolation-error bound and the axes clamped
within their margins. Safety: a preset whose LGS part or any Ref part exceeds
``ncpa.max_preset_rms_nm`` (RMS of the Zernike expansion; for the HO modal offsets, their
norm — modes of unit RMS) is refused
(:class:`PresetRefused`, exit 2), as is a condition outside the table beyond its margins.
"""

from __future__ import annotations

import hashlib

import numpy as np

from morfeo_calib.config.loader import config_sha256
from morfeo_calib.errors import MorfeoError
from morfeo_calib.ncpa.lut import NCPALut, rms
from morfeo_calib.ncpa.model import ngs_field_positions, ref_coefficients, zernike_slopes
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.units import NM

PRESET_VERSION = 1


class PresetRefused(MorfeoError):
    """The preset would exceed the configured amplitude limit (exit 2, nothing written)."""


def ref_offsets(
    cfg, basis, asterism_rotation_deg: float
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per Ref WFS: (differential-NCPA Zernike coefficients [m], slope offsets [rad])."""
    refs = [w for w in cfg.wfs if w.kind == "ref"]
    pos = ngs_field_positions(cfg, [w.source for w in refs], asterism_rotation_deg)
    coeffs = ref_coefficients(cfg.ncpa, basis, pos, cfg.telescope.technical_fov_arcsec)
    return {
        w.name: (coeffs[i], zernike_slopes(cfg, w.name, basis) @ coeffs[i])
        for i, w in enumerate(refs)
    }


def lgs_modal_images(cfg, lut: NCPALut, command_matrix: Product) -> np.ndarray:
    """``Mc·G`` (n_dm_modes, n_basis): the HO loop's modal deformation of each unit Zernike
    of the LUT basis seen by the LGS WFS (``G`` the LGS slope images stacked in
    configuration order, ``Mc`` the command matrix)."""
    mc = np.asarray(command_matrix.datasets["Mc"].data, dtype=float)
    g = np.vstack([lut.slope_images[w.name] for w in cfg.wfs if w.kind == "lgs"])
    if mc.shape != (lut.modal_images.shape[0], g.shape[0]):
        raise MorfeoError(
            f"command matrix of shape {mc.shape} does not match the LUT's "
            f"{lut.modal_images.shape[0]} modes × {g.shape[0]} LGS slopes"
        )
    return mc @ g


def lgs_offsets(
    cfg,
    lut: NCPALut,
    elevation_deg: float,
    derotation_deg: float,
    sodium_altitude_m: float,
    command_matrix: Product | None = None,
):
    """The LGS part of a preset (module docstring), as :func:`make_preset` writes it and
    the gate's ``ncpa_lut_*`` checks read it: (Zernike coefficients [m] interpolated from
    the LUT, slope offsets [rad] per LGS WFS, HO modal offsets [m], their source, the
    interpolation-error bound [m], the clamped axes); raises outside the table."""
    c, err, clamped = lut.coefficients_at(elevation_deg, derotation_deg, sodium_altitude_m)
    slopes = {name: g @ c for name, g in lut.slope_images.items()}
    if command_matrix is not None:
        modal = lgs_modal_images(cfg, lut, command_matrix) @ c
        source = f"command_matrix {command_matrix.key}"
    else:
        modal, source = lut.modal_images @ c, "pupil_dm_fit"
    return c, slopes, modal, source, err, clamped


def make_preset(
    cfg,
    lut: NCPALut,
    elevation_deg: float,
    derotation_deg: float,
    sodium_altitude_m: float,
    asterism_rotation_deg: float = 0.0,
    command_matrix: Product | None = None,
) -> Product:
    """The ``ncpa_preset`` product (module docstring); raises on refusal."""
    c, slopes, modal, source, err, clamped = lgs_offsets(
        cfg, lut, elevation_deg, derotation_deg, sodium_altitude_m, command_matrix
    )
    limit = cfg.ncpa.max_preset_rms_nm * NM
    lgs_rms = rms(c)
    if lgs_rms > limit:
        raise PresetRefused(
            f"LGS preset of {lgs_rms / NM:.1f} nm RMS exceeds ncpa.max_preset_rms_nm "
            f"{cfg.ncpa.max_preset_rms_nm:g} nm at elevation {elevation_deg:g}°, derotation "
            f"{derotation_deg:g}°, sodium altitude {sodium_altitude_m:g} m: refused"
        )
    refs = ref_offsets(cfg, lut.basis_noll, asterism_rotation_deg)
    ref_rms = {}
    for name, (rc, _) in refs.items():
        ref_rms[name] = rms(rc) / NM
        if rms(rc) > limit:
            raise PresetRefused(
                f"Ref offset of {name} ({ref_rms[name]:.1f} nm RMS) exceeds "
                f"ncpa.max_preset_rms_nm {cfg.ncpa.max_preset_rms_nm:g} nm: refused"
            )
    modal_rms = rms(modal)  # modes of unit RMS: ≈ the RMS of the DM shape
    if modal_rms > limit:
        raise PresetRefused(
            f"LGS modal offsets of {modal_rms / NM:.1f} nm RMS exceed ncpa.max_preset_rms_nm "
            f"{cfg.ncpa.max_preset_rms_nm:g} nm: refused"
        )
    ds = {
        "basis_noll": Dataset(np.asarray(lut.basis_noll, dtype=np.int64), "1", ("mode",)),
        "lgs/coefficients": Dataset(c, "m", ("mode",)),
        "lgs/modal_offsets": Dataset(modal, "m", ("dm_mode",)),
    }
    for name, v in slopes.items():
        ds[f"lgs/slope_offsets/{name}"] = Dataset(v, "rad", ("slope",))
    for name, (rc, s) in refs.items():
        ds[f"ref/coefficients/{name}"] = Dataset(rc, "m", ("mode",))
        ds[f"ref/slope_offsets/{name}"] = Dataset(s, "rad", ("slope",))
    conditions = {
        "elevation_deg": float(elevation_deg),
        "derotation_deg": float(derotation_deg),
        "sodium_altitude_m": float(sodium_altitude_m),
        "asterism_rotation_deg": float(asterism_rotation_deg),
    }
    ref_slice = {
        "ncpa.ref_terms": [t.model_dump(mode="json") for t in cfg.ncpa.ref_terms],
        "ncpa.max_preset_rms_nm": cfg.ncpa.max_preset_rms_nm,
        "ngs": [s.model_dump(mode="json") for s in cfg.ngs],
        "telescope": cfg.telescope.model_dump(mode="json"),
        "wfs": [w.model_dump(mode="json") for w in cfg.wfs if w.kind == "ref"],
    }
    doc = {
        "product": "ncpa_preset",
        "version": PRESET_VERSION,
        "lut": lut.key,
        "mc": None if command_matrix is None else command_matrix.key,
        "conditions": conditions,
        "config": ref_slice,
    }
    key = hashlib.sha256(canonical_json(doc).encode()).hexdigest()
    return Product(
        product="ncpa_preset",
        key=key,
        datasets=ds,
        config_sha256=config_sha256(cfg),
        config_slice=ref_slice,
        inputs={
            k: v
            for k, v in (
                ("ncpa_lut", lut.key),
                ("command_matrix", command_matrix and command_matrix.key),
            )
            if v
        },
        conditions=conditions,
        metadata={
            "lut_key": lut.key,
            "lut_version": int(lut.version),
            "lut_root_key": lut.root_key,
            "modal_offsets_from": source,
            "command_matrix_elevation_deg": None
            if command_matrix is None
            else command_matrix.conditions.get("elevation_deg"),
            "interpolation_error_nm": err / NM,
            "clamped_axes": list(clamped),
            "lgs_rms_nm": lgs_rms / NM,
            "lgs_modal_offsets_rms_nm": modal_rms / NM,
            "ref_rms_nm": ref_rms,
            "max_preset_rms_nm": float(cfg.ncpa.max_preset_rms_nm),
            "dm_modes": dict(lut.dm_modes),
            "convention": "LGS: e = -Mc s + r with r = lgs/modal_offsets (or subtract "
            "lgs/slope_offsets from the LGS slopes); Ref: subtract ref/slope_offsets from "
            "the Ref WFS slopes",
        },
    )
