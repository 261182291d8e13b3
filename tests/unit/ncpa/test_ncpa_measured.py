"""A measured HDF5 table as the LUT source (ncpa/measured.py): read onto the LUT basis
with its own axes, pinned by its SHA-256; a changed, malformed or NaN file is refused."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from morfeo_calib.modes.planes import plane_models
from morfeo_calib.ncpa.measured import MeasuredTableError, file_sha256
from morfeo_calib.ncpa.stage import build_lut


def _write(path, coefficients, noll=(5, 8)):
    with h5py.File(path, "w") as f:
        f["elevation_deg"] = np.array([35.0, 55.0, 75.0])
        f["derotation_deg"] = np.arange(6) * 60.0
        f["sodium_altitude_m"] = np.array([88e3, 92e3])
        f["noll"] = np.asarray(noll)
        f["coefficients"] = coefficients
    return path


def _cfg(cfg, path, sha=None):
    ncpa = cfg.ncpa.model_copy(
        update={
            "lgs_terms": (),
            "lgs_table_path": str(path),
            "lgs_table_sha256": sha or file_sha256(path),
        }
    )
    return cfg.model_copy(update={"ncpa": ncpa})


def _m2c(cfg):
    planes = plane_models(cfg)
    return {d.name: np.zeros((planes[d.name].n_actuators, d.n_modes)) for d in cfg.dms}


def test_measured_table_is_the_lut(mini_cfg, tmp_path):
    rng = np.random.default_rng(0)
    c = 1e-8 * rng.standard_normal((3, 6, 2, 2))
    path = _write(tmp_path / "t.h5", c)
    lut = build_lut(_cfg(mini_cfg, path), _m2c(mini_cfg))
    assert lut.axes.shape == (3, 6, 2) and lut.basis_noll[0] == 5
    np.testing.assert_array_equal(lut.coefficients[..., 0], c[..., 0])
    np.testing.assert_array_equal(lut.coefficients[..., 3], c[..., 1])  # Noll 8
    assert np.all(lut.coefficients[..., [1, 2]] == 0)
    assert lut.axes.elevation_margin_deg == mini_cfg.ncpa.elevation_margin_deg


def test_changed_or_bad_tables_are_refused(mini_cfg, tmp_path):
    good = _write(tmp_path / "t.h5", np.zeros((3, 6, 2, 2)))
    cfg = _cfg(mini_cfg, good)
    _write(good, np.ones((3, 6, 2, 2)) * 1e-9)  # changed after pinning
    with pytest.raises(MeasuredTableError, match="differs from ncpa.lgs_table_sha256"):
        build_lut(cfg, _m2c(mini_cfg))
    nan = np.zeros((3, 6, 2, 2))
    nan[0, 0, 0, 0] = np.nan
    for data, noll, msg in (
        (nan, (5, 8), "non-finite"),
        (np.zeros((3, 6, 2, 3)), (5, 8), "shape"),
        (np.zeros((3, 6, 2, 2)), (4, 8), "within the LUT basis"),
    ):
        p = _write(tmp_path / "b.h5", data, noll)
        with pytest.raises(MeasuredTableError, match=msg):
            build_lut(_cfg(mini_cfg, p), _m2c(mini_cfg))


def test_table_and_model_are_exclusive(mini_cfg):
    from morfeo_calib.config.validators import physical_problems

    def problems(**update):
        cfg = mini_cfg.model_copy(update={"ncpa": mini_cfg.ncpa.model_copy(update=update)})
        return [p.format() for p in physical_problems(cfg) if p.loc[:1] == ("ncpa",)]

    assert problems() == []
    (msg,) = problems(lgs_table_path="x.h5", lgs_table_sha256="0" * 64)
    assert msg.startswith("ncpa.lgs_table_path: give lgs_terms (a model) or lgs_table_path")
    assert "'x.h5'" in msg
    (msg,) = problems(lgs_terms=(), lgs_table_path="x.h5")
    assert msg.startswith("ncpa.lgs_table_path: lgs_table_path and lgs_table_sha256 go together")
