"""One product ↔ one HDF5 file: round trip, attributes, refusals, integrity, atomicity."""

from __future__ import annotations

import json
import os
import re
from datetime import UTC, datetime, timedelta

import h5py
import numpy as np
import pytest

import morfeo_calib
from morfeo_calib.errors import ProductIntegrityError, ProductNotFoundError, StoreIOError
from morfeo_calib.products import hdf5io, registry
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.hdf5io import (
    array_sha256,
    chunk_shape,
    dataset_checksums,
    read_product,
    verify_file,
    write_product,
)
from morfeo_calib.products.product import Dataset

DTYPES = [
    np.float32, np.float64, np.complex64, np.complex128, np.int8, np.int16, np.int32,
    np.int64, np.uint8, np.uint16, np.uint32, np.uint64, np.bool_,
]  # fmt: skip


def _array(dtype, shape, rng):
    dtype = np.dtype(dtype)
    if dtype.kind == "b":
        return rng.random(shape) > 0.5
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
    if dtype.kind == "c":
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
    return rng.standard_normal(shape).astype(dtype)


def test_round_trip_every_dtype_and_shape(tmp_path, make_product):
    rng = np.random.default_rng(1)
    datasets = {}
    for dt in DTYPES:
        name = np.dtype(dt).name
        datasets[f"arrays/{name}/m"] = Dataset(_array(dt, (7, 5), rng), "m", ("row", "col"))
        datasets[f"arrays/{name}/cube"] = Dataset(_array(dt, (3, 4, 2), rng), "1", ("a", "b", "c"))
        datasets[f"arrays/{name}/scalar"] = Dataset(_array(dt, (), rng), "s", ())
        datasets[f"arrays/{name}/empty"] = Dataset(_array(dt, (0, 3), rng), "rad", ("n", "k"))
    p = make_product(datasets=datasets, metadata={"solver": "cholesky", "tol": 1e-9})
    path = tmp_path / "p.h5"
    write_product(p, path)
    q = read_product(path)
    assert sorted(q.datasets) == sorted(p.datasets)
    for name, ds in p.datasets.items():
        got = q.datasets[name]
        assert got.dtype == ds.dtype, name
        assert got.shape == ds.shape, name
        assert got.units == ds.units and got.dims == ds.dims, name
        np.testing.assert_array_equal(got.data, ds.data, err_msg=name)
    for field in ("product", "key", "config_sha256", "config_slice", "inputs", "conditions"):
        assert getattr(q, field) == getattr(p, field), field
    assert q.metadata == {"solver": "cholesky", "tol": 1e-9}
    assert q.provenance["schema_version"] == 1
    assert q.provenance["software_version"] == morfeo_calib.__version__


def test_root_and_dataset_attributes(tmp_path, make_product):
    p = make_product(metadata={"note": "μ-test"})
    path = tmp_path / "p.h5"
    before = datetime.now(UTC)
    write_product(p, path)
    with h5py.File(path, "r") as f:
        a = dict(f.attrs)
        assert a["product"] == "test_store"
        assert a["schema_version"] == 1
        assert a["key"] == p.key
        created = datetime.fromisoformat(a["created_utc"])
        assert created.utcoffset() == timedelta(0)
        assert before - timedelta(seconds=1) <= created <= datetime.now(UTC)
        assert a["software_version"] == morfeo_calib.__version__
        assert a["conventions_version"] == morfeo_calib.CONVENTIONS_VERSION
        sha = hdf5io.git_sha()
        if sha is None:
            assert "git_sha" not in a
        else:
            assert re.fullmatch(r"[0-9a-f]{40}", a["git_sha"]) and a["git_sha"] == sha
        assert a["config_sha256"] == "c" * 64
        assert a["config_slice"] == canonical_json(p.config_slice)
        assert json.loads(a["inputs"]) == p.inputs
        assert json.loads(a["conditions"]) == {"elevation_deg": 60.0}
        assert json.loads(a["metadata"]) == {"note": "μ-test"}
        for name, ds in p.datasets.items():
            h = f[name]
            assert h.attrs["units"] == ds.units
            assert json.loads(h.attrs["dims"]) == list(ds.dims)
            assert h.attrs["dtype"] == ds.data.dtype.str
            assert h.attrs["sha256"] == array_sha256(ds.data)
            assert h.fletcher32 and h.chunks is not None
            assert h.compression is None
        assert isinstance(f["blocks/LGSWFS1"], h5py.Group)


def test_checksum_ignores_byte_order_and_memory_layout(tmp_path, make_product):
    a = np.random.default_rng(2).standard_normal((6, 9))
    assert array_sha256(a) == array_sha256(a.astype(">f8")) == array_sha256(np.asfortranarray(a))
    assert array_sha256(a) != array_sha256(a.astype(np.float32))
    p = make_product(datasets={"be": Dataset(a.astype(">f8").T, "m", ("x", "y"))})
    write_product(p, tmp_path / "p.h5")
    q = read_product(tmp_path / "p.h5")
    assert q.datasets["be"].dtype.str == "<f8"
    np.testing.assert_array_equal(q.datasets["be"].data, a.T)
    assert dataset_checksums(tmp_path / "p.h5")["be"] == array_sha256(a.T)


def test_rebuilding_gives_identical_dataset_checksums(tmp_path, make_product):
    """(d) the same data written twice: identical dataset checksums, recorded and recomputed."""
    write_product(make_product(seed=5), tmp_path / "a.h5")
    write_product(make_product(seed=5), tmp_path / "b.h5")
    a, b = dataset_checksums(tmp_path / "a.h5"), dataset_checksums(tmp_path / "b.h5")
    assert a == b and len(a) == 3
    assert dataset_checksums(tmp_path / "b.h5", recompute=True) == a
    write_product(make_product(seed=6), tmp_path / "c.h5")
    assert dataset_checksums(tmp_path / "c.h5") != a


def test_chunk_shape_choice():
    mib = 2**20
    assert chunk_shape((16384, 8192), 4) == (128, 8192)
    assert chunk_shape((39000, 35000), 4) == (29, 35000)
    assert chunk_shape((300, 200), 8) == (300, 200)
    assert chunk_shape((10**8,), 8) == (4 * mib // 8,)
    assert chunk_shape((3, 2_000_000), 4) == (1, mib)
    assert chunk_shape((5, 7, 1000, 1000), 8) == (1, 1, 524, 1000)
    assert chunk_shape((), 8) is None
    assert chunk_shape((0, 5), 8) is None
    for shape, itemsize in [((39000, 35000), 4), ((10**8,), 16), ((5, 7, 999, 1001), 8)]:
        ch = chunk_shape(shape, itemsize)
        assert np.prod(ch) * itemsize <= 4 * mib
        assert all(1 <= c <= s for c, s in zip(ch, shape, strict=True))


def test_large_dataset_is_split_in_chunks_and_hashed_in_slabs(tmp_path, make_product, monkeypatch):
    monkeypatch.setattr(hdf5io, "CHUNK_TARGET_BYTES", 64 * 1024)
    a = np.random.default_rng(3).standard_normal((300, 257))
    write_product(make_product(datasets={"big": Dataset(a, "m", ("r", "c"))}), tmp_path / "p.h5")
    with h5py.File(tmp_path / "p.h5", "r") as f:
        h = f["big"]
        assert h.chunks == (31, 257) and h.id.get_num_chunks() == 10
        blocks = list(hdf5io.iter_blocks(h, block_bytes=200 * 1024))
        assert len(blocks) > 1 and all(len(b) % 31 == 0 for b in blocks[:-1])
        np.testing.assert_array_equal(np.concatenate(blocks), a)
        assert hdf5io.hash_dataset(h, block_bytes=100 * 1024) == array_sha256(a)
    assert verify_file(tmp_path / "p.h5") == []


def test_unknown_product_type_is_refused(tmp_path, make_product, dummy_type):
    path = tmp_path / "dummy.h5"
    write_product(make_product(product="test_dummy"), path)
    registry.unregister("test_dummy")
    with pytest.raises(ProductIntegrityError) as ei:
        read_product(path)
    msg = str(ei.value)
    assert str(path) in msg and "unknown product type 'test_dummy'" in msg
    assert ei.value.exit_code == 3
    problems = verify_file(path)
    assert len(problems) == 1 and problems[0].dataset is None
    assert "unknown product type 'test_dummy'" in problems[0].message


def test_newer_schema_version_is_refused_older_is_read(tmp_path, make_product, dummy_type):
    registry.register(registry.ProductType("test_dummy", 2, "v2"), replace=True)
    path = tmp_path / "v2.h5"
    write_product(make_product(product="test_dummy"), path)
    registry.register(dummy_type, replace=True)  # back to version 1
    with pytest.raises(ProductIntegrityError) as ei:
        read_product(path)
    msg = str(ei.value)
    assert str(path) in msg and "'test_dummy'" in msg
    assert "schema version 2, newer than the version 1" in msg
    registry.register(registry.ProductType("test_dummy", 3, "v3"), replace=True)
    assert read_product(path).provenance["schema_version"] == 2


def test_incomplete_product_is_not_written(tmp_path, make_product, dummy_type):
    p = make_product(product="test_dummy", conditions={"derotation_deg": 0.0})
    del p.datasets["D"]
    with pytest.raises(ValueError, match="missing required dataset 'D'.*'elevation_deg'"):
        write_product(p, tmp_path / "p.h5")
    assert list(tmp_path.iterdir()) == []


def test_tampered_payload_fails_verification(tmp_path, make_product):
    path = tmp_path / "p.h5"
    write_product(make_product(), path)
    with h5py.File(path, "r+") as f:  # rewrite data (HDF5 recomputes Fletcher32, not sha256)
        f["blocks/LGSWFS1/M4/D"][3, 4] += 1.0
    with pytest.raises(ProductIntegrityError) as ei:
        read_product(path)
    assert str(path) in str(ei.value) and "'blocks/LGSWFS1/M4/D'" in str(ei.value)
    assert "sha256 mismatch" in str(ei.value)
    read_product(path, verify=False)  # structurally fine, just not what was written
    [problem] = verify_file(path)
    assert problem.dataset == "blocks/LGSWFS1/M4/D" and "sha256 mismatch" in problem.message
    assert str(path) in problem.format()
    rec, actual = dataset_checksums(path), dataset_checksums(path, recompute=True)
    assert [n for n in rec if rec[n] != actual[n]] == ["blocks/LGSWFS1/M4/D"]


def test_bad_dataset_attributes_are_integrity_errors(tmp_path, make_product):
    path = tmp_path / "p.h5"
    write_product(make_product(), path)
    with h5py.File(path, "r+") as f:
        f["valid"].attrs["dims"] = json.dumps(["a", "b"])
        del f["D"].attrs["units"]
    with pytest.raises(ProductIntegrityError, match="dataset 'D': bad attributes"):
        read_product(path)
    problems = {p.dataset: p.message for p in verify_file(path)}
    assert set(problems) == {"D", "valid"}
    assert "missing attribute units" in problems["D"]
    assert "do not match the 1-d shape" in problems["valid"]


def test_files_that_are_not_products(tmp_path):
    with pytest.raises(ProductNotFoundError, match="no such product file"):
        read_product(tmp_path / "missing.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"\x89HDF not really" * 100)
    with pytest.raises(ProductIntegrityError, match="cannot be opened as HDF5"):
        read_product(junk)
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(ProductIntegrityError, match="not a morfeo_calib product"):
        read_product(plain)
    assert "not a morfeo_calib product" in verify_file(plain)[0].message


def test_truncated_file_is_an_integrity_error(tmp_path, make_product):
    path = tmp_path / "p.h5"
    write_product(make_product(), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ProductIntegrityError, match=re.escape(str(path))):
        read_product(path)
    assert verify_file(path)


def test_failed_write_leaves_no_temporary_and_keeps_the_old_file(
    tmp_path, make_product, monkeypatch
):
    path = tmp_path / "p.h5"
    write_product(make_product(seed=1), path)
    old = dataset_checksums(path)

    def boom(p):
        raise OSError("disk on fire")

    monkeypatch.setattr(hdf5io, "fsync_path", boom)
    with pytest.raises(StoreIOError, match="disk on fire"):
        write_product(make_product(seed=2), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.h5"]
    assert dataset_checksums(path, recompute=True) == old


def test_staged_write_is_invisible_until_commit(tmp_path, make_product):
    path = tmp_path / "p.h5"
    staged = hdf5io.stage_product(make_product(), path)
    assert not path.exists()
    assert staged.tmp.name == f".p.h5.{os.getpid()}.tmp"
    assert read_product(staged.tmp).key == "k0001"
    written = staged.commit()
    assert written.path == path and not staged.tmp.exists()
    assert written.checksums == dataset_checksums(path)
    with pytest.raises(RuntimeError, match="already committed"):
        staged.commit()
    other = hdf5io.stage_product(make_product(seed=9), path)
    other.discard()
    assert not other.tmp.exists()
    assert dataset_checksums(path) == written.checksums


def test_inspect_file_reports_layout_without_reading_payloads(tmp_path, make_product):
    path = tmp_path / "p.h5"
    write_product(make_product(), path)
    info = hdf5io.inspect_file(path)
    assert info["notes"] == []
    assert info["attributes"]["key"] == "k0001"
    by_name = {d["name"]: d for d in info["datasets"]}
    assert by_name["D"]["shape"] == (40, 30) and by_name["D"]["dtype"] == "<f8"
    assert by_name["D"]["dims"] == ("slope", "mode") and by_name["D"]["units"] == "rad/m"
    assert by_name["valid"]["fletcher32"] and by_name["valid"]["nbytes"] == 16
