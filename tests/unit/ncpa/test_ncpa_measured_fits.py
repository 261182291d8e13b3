"""A measured table in FITS (ncpa/measured.py): the same table written as HDF5 and as
FITS gives the same ``ncpa_lut`` datasets; units are read from ``BUNIT`` (km, nm
converted); a NaN, a wrong shape, a non-monotonic axis, a missing or wrong unit or a
missing HDU is refused naming the file, the HDU and the field."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from astropy.io import fits

from morfeo_calib.modes.planes import plane_models
from morfeo_calib.ncpa.measured import MeasuredTableError, file_sha256, write_lgs_table_fits
from morfeo_calib.ncpa.stage import build_lut

EL = np.array([35.0, 55.0, 75.0])
ROT = np.arange(6) * 60.0
NA = np.array([88e3, 92e3])
NOLL = (5, 8, 11)


def _coefficients(seed=0):
    return 1e-8 * np.random.default_rng(seed).standard_normal((3, 6, 2, len(NOLL)))


def _hdf5(path, c, noll=NOLL):
    with h5py.File(path, "w") as f:
        f["elevation_deg"] = EL
        f["derotation_deg"] = ROT
        f["sodium_altitude_m"] = NA
        f["noll"] = np.asarray(noll)
        f["coefficients"] = c
    return path


def _fits(path, c, *, el=EL, units=None, drop=None, noll=NOLL):
    """The layout by hand (astropy), ``units`` overriding the BUNIT of some extensions."""
    units = {"ELEVATION": "deg", "DEROTATION": "deg", "SODIUM_ALTITUDE": "m",
             "COEFFICIENTS": "m", **(units or {})}  # fmt: skip
    scale = {"km": 1e-3, "nm": 1e9}
    data = {"ELEVATION": el, "DEROTATION": ROT, "SODIUM_ALTITUDE": NA,
            "NOLL": np.asarray(noll, dtype=np.int16), "COEFFICIENTS": c}  # fmt: skip
    hdus = [fits.PrimaryHDU()]
    for name, v in data.items():
        if name == drop:
            continue
        u = units.get(name)
        hdu = fits.ImageHDU(np.asarray(v) * scale.get(u, 1) if u else v, name=name)
        if u:
            hdu.header["BUNIT"] = u
        hdus.append(hdu)
    fits.HDUList(hdus).writeto(path, overwrite=True)
    return path


def _cfg(cfg, path):
    ncpa = cfg.ncpa.model_copy(
        update={"lgs_terms": (), "lgs_table_path": str(path), "lgs_table_sha256": file_sha256(path)}
    )
    return cfg.model_copy(update={"ncpa": ncpa})


@pytest.fixture(scope="module")
def m2c(mini_cfg):
    """Random modal bases (the modal images must not vanish for the comparison)."""
    rng = np.random.default_rng(5)
    planes = plane_models(mini_cfg)
    return {
        d.name: rng.standard_normal((planes[d.name].n_actuators, d.n_modes)) for d in mini_cfg.dms
    }


def test_hdf5_and_fits_give_the_same_lut(mini_cfg, m2c, tmp_path):
    c = _coefficients()
    a = build_lut(_cfg(mini_cfg, _hdf5(tmp_path / "t.h5", c)), m2c).to_datasets()
    b = build_lut(_cfg(mini_cfg, _fits(tmp_path / "t.fits", c)), m2c).to_datasets()
    w = tmp_path / "w.fits"  # the package's writer, same layout
    write_lgs_table_fits(w, EL, ROT, NA, NOLL, c)
    bw = build_lut(_cfg(mini_cfg, w), m2c).to_datasets()
    # in other units (km, nm): the same to rounding
    u = _fits(tmp_path / "u.fits", c, units={"SODIUM_ALTITUDE": "km", "COEFFICIENTS": "nm"})
    bu = build_lut(_cfg(mini_cfg, u), m2c).to_datasets()
    assert sorted(a) == sorted(b) == sorted(bw) == sorted(bu)
    assert np.any(a["modal_offsets"].data != 0)
    for name, ds in a.items():
        assert ds.units == b[name].units and ds.dims == b[name].dims
        np.testing.assert_array_equal(ds.data, b[name].data, err_msg=name)
        np.testing.assert_array_equal(ds.data, bw[name].data, err_msg=name)
        scale = float(np.max(np.abs(ds.data), initial=0.0))
        np.testing.assert_allclose(bu[name].data, ds.data, rtol=0, atol=1e-13 * scale, err_msg=name)
    np.testing.assert_array_equal(a["coefficients"].data[..., 3], c[..., 1])  # Noll 8


def test_a_suffix_does_not_decide_the_format(mini_cfg, m2c, tmp_path):
    c = _coefficients(1)
    p = _fits(tmp_path / "table.h5", c)  # FITS content behind an HDF5 name
    lut = build_lut(_cfg(mini_cfg, p), m2c)
    np.testing.assert_array_equal(lut.coefficients[..., 0], c[..., 0])
    junk = tmp_path / "junk.fits"
    junk.write_bytes(b"not a table at all")
    with pytest.raises(MeasuredTableError, match="neither HDF5 nor FITS"):
        build_lut(_cfg(mini_cfg, junk), m2c)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"nan": True}, r"t\.fits: coefficients hold non-finite values \(1\)"),
        ({"shape": True}, r"coefficients of shape \(3, 6, 2, 2\), axes × noll \(3, 6, 2, 3\)"),
        ({"el": np.array([35.0, 75.0, 55.0])}, "axis elevation_deg: nodes must increase"),
        (
            {"units": {"ELEVATION": None}},
            r"HDU \d \(ELEVATION, elevation_deg\): header keyword "
            "BUNIT missing",
        ),  # fmt: skip
        (
            {"units": {"COEFFICIENTS": "deg"}},
            r"HDU \d \(COEFFICIENTS, coefficients\): unit "
            "'deg' is not convertible to 'm'",
        ),  # fmt: skip
        ({"drop": "NOLL"}, r"missing image HDU\(s\) EXTNAME \['NOLL'\]"),
        ({"noll": (5, 8, 4)}, "within the LUT basis"),
    ],
)
def test_bad_fits_tables_are_refused(mini_cfg, m2c, tmp_path, kwargs, message):
    c = _coefficients()
    if kwargs.pop("nan", False):
        c[1, 2, 0, 1] = np.nan
    if kwargs.pop("shape", False):
        c = c[..., :2]
    p = _fits(tmp_path / "t.fits", c, **kwargs)
    with pytest.raises(MeasuredTableError, match=message) as info:
        build_lut(_cfg(mini_cfg, p), m2c)
    assert "ncpa.lgs_table_path" in str(info.value) and "t.fits" in str(info.value)


def test_hdf5_units_attribute_is_checked_when_given(mini_cfg, m2c, tmp_path):
    c = _coefficients()
    p = _hdf5(tmp_path / "t.h5", c * 1e9)
    with h5py.File(p, "r+") as f:
        f["coefficients"].attrs["units"] = "nm"
    lut = build_lut(_cfg(mini_cfg, p), m2c)
    np.testing.assert_allclose(lut.coefficients[..., 0], c[..., 0], rtol=1e-14)
    with h5py.File(p, "r+") as f:
        f["elevation_deg"].attrs["units"] = "m"
    with pytest.raises(MeasuredTableError, match=r"/elevation_deg: unit 'm' is not convertible"):
        build_lut(_cfg(mini_cfg, p), m2c)
