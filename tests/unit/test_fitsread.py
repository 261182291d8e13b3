"""Issue 30: a truncated or corrupt FITS file handed to a reader (measured interaction
matrices, a measured NCPA table) is refused with its file name (exit 2), never a
``ValueError`` traceback from astropy's lazy reading; a complete file still reads."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.misregistration.measured_io import (
    BadMeasurement,
    read_measured,
    write_measured_fits,
)
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.ncpa.measured import MeasuredTableError, _read_fits, write_lgs_table_fits


def _measured(path):
    m = MeasuredInteraction("LGSWFS1", "M4", (5, 6, 7), np.arange(3000.0).reshape(1000, 3), 30.0)
    return write_measured_fits(path, [m])


def _table(path):
    el, rot, na = np.array([40.0, 60.0, 80.0]), np.arange(8) * 45.0, np.array([85e3, 95e3])
    c = 1e-8 * np.ones((3, 8, 2, 2))
    return write_lgs_table_fits(path, el, rot, na, (5, 6), c)


def _cuts(n: int) -> list[int]:
    """Lengths that cut a header, the header/data boundary, and the data."""
    return sorted({100, 2880, 3000, n // 2, n - 1})


def test_truncated_measured_fits_is_refused_naming_the_file(tmp_path):
    good = _measured(tmp_path / "good.fits")
    assert read_measured(good)[0].matrix.shape == (1000, 3)  # the complete file reads
    data = good.read_bytes()
    for n in _cuts(len(data)):
        bad = tmp_path / f"cut{n}.fits"
        bad.write_bytes(data[:n])
        with pytest.raises(BadMeasurement, match=rf"cut{n}\.fits") as exc:
            read_measured(bad)
        assert n == 2880 or "not a readable FITS file" in str(exc.value)  # 2880: a primary


def test_truncated_ncpa_table_fits_is_refused_naming_the_file(tmp_path):
    good = _table(tmp_path / "t.fits")
    assert _read_fits(good, "ncpa.lgs_table_path t.fits")["coefficients"].shape == (3, 8, 2, 2)
    data = good.read_bytes()
    for n in _cuts(len(data)):
        bad = tmp_path / f"t{n}.fits"
        bad.write_bytes(data[:n])
        with pytest.raises(MeasuredTableError, match=rf"t{n}\.fits") as exc:
            _read_fits(bad, f"ncpa.lgs_table_path {bad}")
        assert n == 2880 or "not a readable FITS file" in str(exc.value)
