"""Issue 30: flux-map files that cannot be read end in one ``error:`` line naming the
file, with the README's exit code — 3 for a corrupt or truncated HDF5 file (integrity),
2 for a ``version`` attribute this reader does not know (a string, 1.7, 2) — never a
traceback, never exit 5 ("the OS refused"), and nothing written to the store."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.errors import EXIT_INTEGRITY, EXIT_USAGE
from morfeo_calib.pupil.fit import FluxMap, model_flux
from morfeo_calib.pupil.flux_io import read_flux, write_flux
from morfeo_calib.sensors.lenslets import PupilImage
from tests.conftest import MINI
from tests.integration.test_cli_edges import _one_error_line, invoke


@pytest.fixture(scope="module")
def good(mini_cfg, tmp_path_factory):
    """A readable flux file of LGSWFS1 (the pupil model's map, 0.2 subaperture off)."""
    w = mini_cfg.wfs[0]
    flux = model_flux(derived.lenslet_grid(mini_cfg, w), derived.pupil(mini_cfg),
                      PupilImage(0.2, 0.0), 1000.0)  # fmt: skip
    path = tmp_path_factory.mktemp("flux") / "good.h5"
    write_flux(path, [FluxMap(w.name, flux, np.sqrt(flux + 25.0))])
    assert [m.wfs for m in read_flux(path)] == [w.name]
    return path


def _estimate(path, store):
    return invoke(
        "pupil", "estimate", "--config", str(MINI), "--store", str(store), "--measured", str(path)
    )


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9])
def test_a_truncated_flux_file_is_an_integrity_error_naming_it(good, tmp_path, keep):
    bad = tmp_path / "cut.h5"
    data = good.read_bytes()
    bad.write_bytes(data[: int(keep * len(data))])
    r = _estimate(bad, tmp_path / "s")
    assert r.returncode == EXIT_INTEGRITY, r.stdout + r.stderr
    line = _one_error_line(r)
    assert "cut.h5" in line and "truncated" in line
    assert not (tmp_path / "s").exists()


def test_a_flux_file_with_corrupted_structures_is_an_integrity_error(good, tmp_path):
    data = bytearray(good.read_bytes())
    # the superblock's addresses (after the 8-byte signature and version bytes)
    for i in range(24, 48):
        data[i] ^= 0xFF
    bad = tmp_path / "garbled.h5"
    bad.write_bytes(bytes(data))
    r = _estimate(bad, tmp_path / "s")
    assert r.returncode == EXIT_INTEGRITY, r.stdout + r.stderr
    assert "garbled.h5" in _one_error_line(r)


@pytest.mark.parametrize("version", ["one", b"1", 1.7, 2, -1, np.nan, np.array([1, 1])])
def test_an_unknown_version_is_refused_naming_the_attribute(good, tmp_path, version):
    bad = tmp_path / "ver.h5"
    bad.write_bytes(good.read_bytes())
    with h5py.File(bad, "r+") as f:
        f.attrs["version"] = version
    r = _estimate(bad, tmp_path / "s")
    assert r.returncode == EXIT_USAGE, r.stdout + r.stderr
    line = _one_error_line(r)
    assert "ver.h5" in line and "'version'" in line and "expected 1" in line
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("version", [1, 1.0, np.int64(1)])
def test_version_one_is_read(good, tmp_path, version):
    ok = tmp_path / "v1.h5"
    ok.write_bytes(good.read_bytes())
    with h5py.File(ok, "r+") as f:
        f.attrs["version"] = version
    assert len(read_flux(ok)) == 1
