"""``morfeo-calib store`` sub-commands, through typer's CliRunner."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from morfeo_calib.cli import common
from morfeo_calib.cli.store_cmd import app
from morfeo_calib.products import registry
from morfeo_calib.products.hdf5io import write_product
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store

runner = CliRunner()


@pytest.fixture(autouse=True)
def wide_console(monkeypatch):
    """Render tables 200 columns wide so that cells are not folded mid-word."""
    for con in (common.console, common.err_console):
        monkeypatch.setattr(con, "_width", 200)


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    return result


@pytest.fixture
def store(tmp_path, make_product):
    st = Store(tmp_path / "st")
    st.write(make_product(key="a1b2c3d4e5f60718", seed=1))
    st.write(
        make_product(
            key="ffee0011",
            product="test_store_b",
            seed=2,
            conditions={"elevation_deg": 45.0},
            datasets={"Mc": Dataset(np.ones((3, 4), np.float32), "m/rad", ("dm", "slope"))},
        )
    )
    return st


def test_list(store, make_product):
    r = invoke("list", "--store", store.root)
    assert r.exit_code == 0
    assert "2 products" in r.output
    assert "a1b2c3d4e5f6" in r.output and "a1b2c3d4e5f60718" not in r.output
    assert "test_store_b" in r.output and '{"elevation_deg":45.0}' in r.output
    store.write(make_product(key="patterned", conditions={"validity": [True, False]}))
    r = invoke("list", "--store", store.root)
    assert '{"validity":[true,false]}' in r.output  # shown verbatim, not read as markup
    r = invoke("list", "--store", store.root, "--product", "test_store_c")
    assert r.exit_code == 0 and "no products" in r.output
    r = invoke("list", "--store", store.root / "absent")
    assert r.exit_code == 2 and "no product store here" in r.output


def test_inspect_by_key_prefix_and_by_path(store):
    r = invoke("inspect", "ffee", "--store", store.root)
    assert r.exit_code == 0, r.output
    for text in ("test_store_b", "schema_version", "Mc", "3×4", "<f4", "m/rad", "fletcher32"):
        assert text in r.output
    path = store.path_for("test_store", "a1b2c3d4e5f60718")
    r = invoke("inspect", path, "--verify")
    assert r.exit_code == 0 and "every checksum verified" in r.output
    assert "slope, mode" in r.output and "|b1" in r.output
    r = invoke("inspect", "zzz", "--store", store.root)
    assert r.exit_code == 2 and "no product with key zzz" in r.output


def test_inspect_unknown_type_warns(tmp_path, make_product, dummy_type):
    path = tmp_path / "dummy.h5"
    write_product(make_product(product="test_dummy"), path)
    registry.unregister("test_dummy")
    r = invoke("inspect", path)
    assert r.exit_code == 0
    assert "warning" in r.output and "unknown product type 'test_dummy'" in r.output


def test_inspect_garbage_file_exits_3(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5" * 64)
    r = invoke("inspect", junk)
    assert r.exit_code == 3 and "cannot be opened as HDF5" in r.output


def test_verify_ok_then_exit_3_naming_file_and_dataset(store):
    r = invoke("verify", "--store", store.root)
    assert r.exit_code == 0 and "ok 2 products" in r.output
    path = store.path_for("test_store_b", "ffee0011")
    with h5py.File(path, "r+") as f:
        f["Mc"][1, 2] = -1.0
    r = invoke("verify", "--store", store.root)
    assert r.exit_code == 3
    assert f"{path}: dataset 'Mc': sha256 mismatch" in r.output
    assert "1 problem in 1 of 2 products" in r.output
    r = invoke("verify", "a1b2c3d4e5f60718", "--store", store.root)
    assert r.exit_code == 0 and "ok 1 product" in r.output


def test_verify_detects_a_flipped_payload_bit(store):
    path = store.path_for("test_store", "a1b2c3d4e5f60718")
    with h5py.File(path, "r") as f:
        offset = f["D"].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 100] ^= 0x10
    path.write_bytes(bytes(data))
    r = invoke("verify", "--store", store.root)
    assert r.exit_code == 3
    assert f"{path}: dataset 'D': payload unreadable" in r.output
    r = invoke("inspect", path, "--verify")
    assert r.exit_code == 3 and "dataset 'D'" in r.output


def test_verify_reports_missing_files_and_orphans(store, make_product):
    store.path_for("test_store_b", "ffee0011").unlink()
    write_product(make_product(key="orphan"), store.path_for("test_store", "orphan"))
    r = invoke("verify", "--store", store.root)
    assert r.exit_code == 3
    assert "listed in the catalog but missing" in r.output
    assert "orphan.h5: product file not listed in the catalog" in r.output


def test_diff(store, tmp_path, make_product):
    other = tmp_path / "other.h5"
    p = make_product(key="x", seed=1)
    p.datasets["D"] = Dataset(p.datasets["D"].data + 1e-3, "rad/m", ("slope", "mode"))
    write_product(p, other)
    r = invoke("diff", "a1b2", other, "--store", store.root)
    assert r.exit_code == 1, r.output  # issue 30: differing products exit 1, as diff(1)
    assert "different" in r.output and "1.000e-03" in r.output
    assert "3 datasets, 1 differing" in r.output
    r = invoke("diff", "a1b2", "ffee", "--store", store.root)
    assert r.exit_code == 1 and "only_b" in r.output and "4 datasets, 4 differing" in r.output


def test_diff_exits_0_for_equal_products_and_1_for_units_or_dtype(store, tmp_path, make_product):
    """Equal: the same file, or a rewrite of the same datasets (another key, another
    time). Values equal but units or dtype changed: the products differ."""
    a = store.root / store.resolve("a1b2").path
    r = invoke("diff", "a1b2", "a1b2", "--store", store.root)
    assert r.exit_code == 0 and "0 differing" in r.output, r.output
    twin = tmp_path / "twin.h5"
    write_product(make_product(key="twin", seed=1), twin)
    r = invoke("diff", a, twin, "--store", store.root)
    assert r.exit_code == 0, r.output
    for name, change in (("units", "m"), ("dtype", np.float32)):
        p = make_product(key=name, seed=1)
        d = p.datasets["D"]
        p.datasets["D"] = (
            Dataset(d.data, change, d.dims) if name == "units"
            else Dataset(d.data.astype(change), d.units, d.dims)
        )  # fmt: skip
        path = tmp_path / f"{name}.h5"
        write_product(p, path)
        r = invoke("diff", a, path, "--store", store.root)
        assert r.exit_code == 1 and "1 differing" in r.output, (name, r.output)
