"""The store: catalog, idempotent writes, lookup, verify, stale temporaries, diff."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import h5py
import numpy as np
import pytest

from morfeo_calib.errors import ProductIntegrityError, ProductNotFoundError
from morfeo_calib.products.hdf5io import dataset_checksums, write_product
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store, diff


def test_write_read_and_catalog_entry(tmp_path, make_product):
    store = Store(tmp_path / "st")
    p = make_product(key="abc", inputs={"pupil": "p1", "dm": "d1"})
    path = store.write(p)
    assert path == tmp_path / "st" / "products" / "test_store" / "abc.h5"
    assert store.has("abc") and not store.has("other")
    [e] = store.entries()
    assert (e.key, e.product, e.schema_version) == ("abc", "test_store", 1)
    assert e.path == "products/test_store/abc.h5"
    assert e.conditions == {"elevation_deg": 60.0}
    assert e.inputs == {"pupil": "p1", "dm": "d1"}
    assert e.config_sha256 == "c" * 64
    assert e.datasets == dataset_checksums(path)
    assert e.created_utc.endswith("Z")
    doc = json.loads((tmp_path / "st" / "catalog.json").read_text())
    assert doc["format"] == "morfeo_calib.catalog" and list(doc["entries"]) == ["abc"]
    q = store.read("abc")
    np.testing.assert_array_equal(q.datasets["D"].data, p.datasets["D"].data)
    assert store.entries("test_store_b") == []
    with pytest.raises(ProductNotFoundError, match="no product with key nope"):
        store.read("nope")


def test_rewriting_a_key_is_idempotent(tmp_path, make_product):
    """(d) same data twice: one entry, identical dataset checksums."""
    store = Store(tmp_path)
    store.write(make_product(key="k", seed=1))
    first = store.entries()[0]
    store.write(make_product(key="k", seed=1))
    [second] = store.entries()
    assert second.datasets == first.datasets
    assert second.created_utc >= first.created_utc
    store.write(make_product(key="k", seed=2))
    [third] = store.entries()
    assert third.datasets != first.datasets
    assert store.verify() == []
    assert sorted(p.name for p in (tmp_path / "products" / "test_store").iterdir()) == ["k.h5"]


def test_key_of_another_type_is_refused(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product(key="k"))
    with pytest.raises(ValueError, match="already used by a 'test_store' product"):
        store.write(make_product(key="k", product="test_store_b"))


def test_missing_file_is_reported(tmp_path, make_product):
    store = Store(tmp_path)
    path = store.write(make_product(key="gone"))
    path.unlink()
    assert not store.has("gone")
    with pytest.raises(ProductIntegrityError, match="listed in the catalog but missing"):
        store.read("gone")
    [problem] = store.verify()
    assert problem.key == "gone" and problem.path == str(path)
    assert store.verify(["unknown"])[0].message == "key unknown is not in the catalog"


def test_verify_names_file_and_dataset(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product(key="a", seed=1))
    path = store.write(make_product(key="b", seed=2))
    assert store.verify() == []
    with h5py.File(path, "r+") as f:
        f["D"][0, 0] = 42.0
    problems = store.verify()
    assert [(p.key, p.path, p.dataset) for p in problems] == [("b", str(path), "D")]
    assert "sha256 mismatch" in problems[0].message
    assert store.verify(["a"]) == []
    with pytest.raises(ProductIntegrityError, match="dataset 'D'"):
        store.read("b")


def test_file_differing_from_its_catalog_entry_is_reported(tmp_path, make_product):
    store = Store(tmp_path)
    path = store.write(make_product(key="k", seed=1))
    write_product(make_product(key="k", seed=2), path)  # intact file, but not the listed one
    problems = store.verify()
    messages = {p.message for p in problems}
    assert {m for m in messages if m.startswith("dataset")} == {
        f"dataset {n!r}: sha256 differs from the catalog's"
        for n in ("D", "blocks/LGSWFS1/M4/D", "valid")
    }
    # a rewritten file also has its own creation time and header checksum
    assert "header checksum differs from the catalog's" in messages
    assert any(m.startswith("file created_utc") for m in messages)
    with pytest.raises(ProductIntegrityError, match="differs from the catalog"):
        store.read("k")


@pytest.fixture
def grid_store(tmp_path, make_product):
    store = Store(tmp_path)
    for i, elev in enumerate([30.0, 45.0, 60.0, 75.0]):
        for validity in ("all", "lgs1_off"):
            store.write(
                make_product(
                    key=f"cm{i}{validity}",
                    product="test_store_b",
                    conditions={"elevation_deg": elev, "validity": validity},
                )
            )
    store.write(make_product(key="im", conditions={"elevation_deg": 60.0}))
    return store


def test_lookup_exact_and_nearest_within_tolerance(grid_store):
    look = grid_store.lookup
    assert look("test_store_b", {"elevation_deg": 45, "validity": "all"}).key == "cm1all"
    e = look("test_store_b", {"elevation_deg": 57.3, "validity": "lgs1_off"}, {"elevation_deg": 5})
    assert e.key == "cm2lgs1_off" and e.conditions["elevation_deg"] == 60.0
    e = look("test_store_b", {"elevation_deg": 52.0, "validity": "all"}, {"elevation_deg": 10})
    assert e.key == "cm1all"
    e = look("test_store_b", {"elevation_deg": 52.5, "validity": "all"}, {"elevation_deg": 10})
    assert e.key == "cm1all"  # tie between 45 and 60 goes to the smaller elevation
    assert look("test_store", {"elevation_deg": np.float64(60.0)}).key == "im"


def test_lookup_errors_list_the_available_nodes(grid_store):
    with pytest.raises(ProductNotFoundError) as ei:
        grid_store.lookup(
            "test_store_b", {"elevation_deg": 57.3, "validity": "all"}, {"elevation_deg": 2}
        )
    msg = str(ei.value)
    assert "'test_store_b'" in msg and '{"elevation_deg":57.3,"validity":"all"}' in msg
    assert 'within tolerances {"elevation_deg":2.0}' in msg
    assert "available nodes (8)" in msg
    assert '{"elevation_deg":30.0,"validity":"all"}' in msg
    assert '{"elevation_deg":75.0,"validity":"lgs1_off"}' in msg
    assert ei.value.exit_code == 2
    with pytest.raises(ProductNotFoundError, match="exact match"):
        grid_store.lookup("test_store_b", {"elevation_deg": 60.001, "validity": "all"})
    with pytest.raises(ProductNotFoundError, match="available nodes"):
        grid_store.lookup("test_store_b", {"elevation_deg": 60.0, "validity": "none"}, {})
    with pytest.raises(ProductNotFoundError, match="available nodes"):  # condition names differ
        grid_store.lookup("test_store_b", {"elevation_deg": 60.0})
    with pytest.raises(
        ProductNotFoundError, match="product types present: test_store, test_store_b"
    ):
        grid_store.lookup("reconstructor", {"elevation_deg": 60.0})


def test_lookup_argument_checks(grid_store):
    with pytest.raises(ValueError, match="not a numeric condition"):
        grid_store.lookup("test_store_b", {"elevation_deg": 60, "validity": "all"}, {"x": 1})
    with pytest.raises(ValueError, match="not a numeric condition"):
        grid_store.lookup("test_store_b", {"elevation_deg": 60, "validity": "all"}, {"validity": 1})
    with pytest.raises(ValueError, match="finite and >= 0"):
        grid_store.lookup(
            "test_store_b", {"elevation_deg": 60, "validity": "a"}, {"elevation_deg": -1}
        )


def test_lookup_does_not_treat_booleans_as_numbers(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product(key="t", conditions={"derotated": True}))
    assert store.lookup("test_store", {"derotated": True}).key == "t"
    with pytest.raises(ProductNotFoundError):
        store.lookup("test_store", {"derotated": 1})


def test_resolve_key_prefix(grid_store):
    assert grid_store.resolve("cm0a").key == "cm0all"
    with pytest.raises(ProductNotFoundError, match="ambiguous"):
        grid_store.resolve("cm0")
    with pytest.raises(ProductNotFoundError, match="no product with key zz"):
        grid_store.resolve("zz")


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product(key="k"))
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    dead_pid = int(dead.stdout)
    d = tmp_path / "products" / "test_store"
    stale = [d / f".k.h5.{dead_pid}.tmp", tmp_path / f".catalog.json.{dead_pid}.tmp"]
    live = d / f".x.h5.{os.getpid()}.tmp"
    unrelated = d / ".notes.tmp"
    for p in (*stale, live, unrelated):
        p.write_bytes(b"partial")
    Store(tmp_path)  # opening cleans
    assert not any(p.exists() for p in stale)
    assert live.exists() and unrelated.exists()
    assert store.verify() == []


def test_orphans_are_files_the_catalog_does_not_list(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product(key="listed"))
    orphan = store.path_for("test_store", "orphan")
    write_product(make_product(key="orphan"), orphan)
    assert store.orphans() == [orphan]
    assert not store.has("orphan")
    store.write(make_product(key="orphan"))
    assert store.orphans() == []


def test_threads_writing_into_one_store(tmp_path, make_product):
    store = Store(tmp_path)
    errors = []

    def work(t):
        try:
            for j in range(5):
                Store(tmp_path).write(make_product(key=f"t{t}-{j}", seed=10 * t + j))
            store.write(make_product(key="same", seed=99))
        except BaseException as exc:  # collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == []
    assert len(store.entries()) == 21
    assert store.verify() == []


def test_corrupt_catalog_is_an_integrity_error(tmp_path, make_product):
    store = Store(tmp_path)
    store.write(make_product())
    (tmp_path / "catalog.json").write_text('{"format": "morfeo_calib.catalog", "entr')
    with pytest.raises(ProductIntegrityError, match="unreadable catalog"):
        store.entries()
    with pytest.raises(ProductNotFoundError, match="no product store here"):
        Store(tmp_path / "absent", create=False)


def test_diff_reports_per_dataset_differences(tmp_path, make_product):
    a = make_product(
        datasets={
            "x": Dataset(np.array([1.0, -2.0, 0.0, np.nan]), "m", ("n",)),
            "z": Dataset(np.array([1 + 1j, 2j]), "m", ("n",)),
            "flag": Dataset(np.array([True, False]), "1", ("n",)),
            "shape": Dataset(np.zeros((2, 2)), "m", ("a", "b")),
            "only_a": Dataset(np.zeros(1), "m", ("n",)),
        }
    )
    b = make_product(
        datasets={
            "x": Dataset(np.array([1.5, -2.0, 0.0, np.nan], dtype=np.float32), "m", ("n",)),
            "z": Dataset(np.array([1 + 1j, 2j]), "m", ("n",)),
            "flag": Dataset(np.array([True, True]), "1", ("n",)),
            "shape": Dataset(np.zeros((2, 3)), "m", ("a", "b")),
            "only_b": Dataset(np.zeros(1), "m", ("n",)),
        }
    )
    write_product(a, tmp_path / "a.h5")
    write_product(b, tmp_path / "b.h5")
    rows = {r.name: r for r in diff(tmp_path / "a.h5", tmp_path / "b.h5")}
    assert rows["x"].status == "different" and rows["x"].dtype_b == "<f4"
    assert rows["x"].max_abs == 0.5 and rows["x"].max_rel == pytest.approx(0.5 / 1.5)
    assert rows["z"].status == "equal" and rows["z"].max_abs == 0.0
    assert rows["flag"].status == "different" and rows["flag"].max_rel == 1.0
    assert rows["shape"].status == "shape" and rows["shape"].max_abs is None
    assert rows["only_a"].status == "only_a" and rows["only_b"].status == "only_b"
    assert rows["D"].status == "equal" and rows["valid"].units_a == "1"
    nan_vs_number = make_product(datasets={"x": Dataset(np.array([1.5, -2, 0, 1]), "m", ("n",))})
    write_product(nan_vs_number, tmp_path / "c.h5")
    rows = {r.name: r for r in diff(tmp_path / "a.h5", tmp_path / "c.h5")}
    assert rows["x"].max_abs == np.inf


def test_partial_read_loads_only_the_named_datasets(tmp_path, make_product):
    """``only``: those datasets, verified; none at all for the metadata; an unknown name
    is an integrity error naming it."""
    store = Store(tmp_path / "st")
    p = make_product(key="abc", inputs={"pupil": "p1"})
    store.write(p)
    q = store.read("abc", only=["blocks/LGSWFS1/M4/D"])
    assert list(q.datasets) == ["blocks/LGSWFS1/M4/D"]
    np.testing.assert_array_equal(
        q.datasets["blocks/LGSWFS1/M4/D"].data, p.datasets["blocks/LGSWFS1/M4/D"].data
    )
    meta = store.read("abc", only=())
    assert meta.datasets == {} and meta.inputs == {"pupil": "p1"}
    with pytest.raises(ProductIntegrityError, match="no dataset 'nope'"):
        store.read("abc", only=["D", "nope"])
