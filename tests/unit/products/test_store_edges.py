"""Issue 20: every corruption of a store is exit 3 with one line, never a traceback or
"ok"; provenance is checked (catalog against the file, inputs against the catalog)."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products.store import Store
from tests.unit.products.test_store_cli import invoke, wide_console  # noqa: F401


@pytest.fixture
def store(tmp_path, make_product):
    st = Store(tmp_path / "st")
    st.write(make_product(key="a1", seed=1))
    st.write(make_product(key="b2", seed=2, inputs={"interaction": "a1"}))
    return st


def _verify(store):
    r = invoke("verify", "--store", store.root)
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    return r


def test_intact_store_verifies(store):
    r = _verify(store)
    assert r.exit_code == 0 and "2 products" in r.output


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"\x00\xff garbage \xfe", "not UTF-8"),
        (b"{ not json", "unreadable catalog"),
        (b"[1, 2, 3]", "not a JSON object"),
        (b'{"format": "morfeo_calib.catalog", "version": 1, "entries": {"x": 3}}', "unreadable"),
        (b"[" * 100000 + b"]" * 100000, "unreadable catalog"),
    ],
    ids=["non-utf8", "garbage", "json-list", "bad-entry", "deep-nesting"],
)
def test_corrupt_catalog_is_exit_3(store, content, why):
    store.catalog_path.write_bytes(content)
    r = _verify(store)
    assert r.exit_code == 3 and why in r.output


def test_catalog_that_is_a_directory_is_exit_3(store):
    store.catalog_path.unlink()
    store.catalog_path.mkdir()
    r = _verify(store)
    assert r.exit_code == 3 and "is a directory" in r.output


def test_deleted_catalog_is_exit_3(store):
    store.catalog_path.unlink()
    r = _verify(store)
    assert r.exit_code == 3 and "catalog is missing but 2 product files" in r.output


def test_empty_directory_is_not_a_store(tmp_path):
    (tmp_path / "empty").mkdir()
    r = invoke("verify", "--store", tmp_path / "empty")
    assert r.exit_code == 3 and "not a product store" in r.output
    r = invoke("list", "--store", tmp_path / "empty")
    assert r.exit_code == 3


def test_new_store_holds_an_empty_catalog(tmp_path):
    st = Store(tmp_path / "new")
    assert st.entries() == [] and st.catalog_path.is_file()
    r = invoke("verify", "--store", st.root)
    assert r.exit_code == 0 and "0 products" in r.output


def test_object_header_damage_is_exit_3(store):
    path = store.root / store.entry("a1").path
    with h5py.File(path, "r") as f:
        header = f["D"].id.get_offset()  # payload start; the header lies before it
        oh = h5py.h5o.get_info(f["D"].id).addr if hasattr(h5py.h5o, "get_info") else None
    data = bytearray(path.read_bytes())
    addr = oh if oh is not None else header - 64
    for i in range(addr, addr + 64):  # smash the dataset's object header
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    r = _verify(store)
    assert r.exit_code == 3 and str(path) in r.output
    with pytest.raises(ProductIntegrityError):
        store.read("a1")


def test_catalog_conditions_are_cross_checked_with_the_file(store):
    doc = json.loads(store.catalog_path.read_text())
    doc["entries"]["a1"]["conditions"] = {"elevation_deg": 30.0}  # lookup would lie
    store.catalog_path.write_text(json.dumps(doc))
    r = _verify(store)
    assert r.exit_code == 3 and "conditions" in r.output and "differ from the catalog" in r.output


def test_catalog_inputs_are_cross_checked_with_the_file(store):
    doc = json.loads(store.catalog_path.read_text())
    doc["entries"]["b2"]["inputs"] = {"interaction": "zz"}
    store.catalog_path.write_text(json.dumps(doc))
    r = _verify(store)
    assert r.exit_code == 3 and "file inputs" in r.output


def test_an_input_key_missing_from_the_catalog_is_reported(store):
    doc = json.loads(store.catalog_path.read_text())
    del doc["entries"]["a1"]
    store.catalog_path.write_text(json.dumps(doc))
    problems = store.verify()
    assert [p.message for p in problems] == ["input 'interaction' (key a1) is not in the catalog"]


def test_entry_under_another_key_is_refused(store):
    doc = json.loads(store.catalog_path.read_text())
    doc["entries"]["zz"] = doc["entries"]["a1"]
    store.catalog_path.write_text(json.dumps(doc))
    assert _verify(store).exit_code == 3


def test_inspect_and_diff_of_non_products_exit_3(tmp_path, store):
    text = tmp_path / "notes.txt"
    text.write_text("not hdf5\n")
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    other = tmp_path / "plain2.h5"
    shutil.copy(plain, other)
    for args in (
        ("inspect", text),
        ("inspect", plain),
        ("diff", text, text),
        ("diff", plain, other),
        ("diff", store.root / store.entry("a1").path, plain),
    ):
        r = invoke(*args, "--store", store.root)
        assert r.exit_code == 3, (args, r.output)


def test_cheap_check_catches_truncation_and_header_changes(store):
    path = store.root / store.entry("a1").path
    assert store.check("a1") == []
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    problems = store.check("a1")
    assert problems and all(p.path == str(path) for p in problems)
    assert "size is" in problems[0].message  # its stamp (issue 30), then what is wrong
    path.write_bytes(data)
    assert store.check("a1") == [] and store.check("a1", full=True) == []


def test_verify_survives_a_file_that_hangs_or_crashes_hdf5(store, monkeypatch):
    """A flipped bit in a root attribute's global-heap entry makes HDF5 loop forever
    (found by the whole-file bit-flip campaign): the CLI verifies in a child process and
    names the file whose verification hangs or dies."""
    import os
    import time

    from morfeo_calib.products import store as store_mod

    real = store_mod.verify_file

    def flaky(path, key=None):
        if key == "a1":
            time.sleep(3600)  # stands for HDF5 stuck in a damaged heap
        if key == "b2":
            os._exit(139)  # stands for a crash inside HDF5
        return real(path, key)

    monkeypatch.setattr(store_mod, "verify_file", flaky)
    problems = store.verify_isolated(timeout_s=5)
    by_key = {p.key: p.message for p in problems}
    assert set(by_key) == {"a1", "b2"}
    assert "did not finish within 5 s" in by_key["a1"]
    assert "died" in by_key["b2"]
    monkeypatch.setattr(store_mod, "verify_file", real)
    assert store.verify_isolated() == []
