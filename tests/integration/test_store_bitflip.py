"""Acceptance (b): any single flipped bit in a dataset's payload is caught by verify.

The payload byte ranges come from HDF5 itself (``get_chunk_info`` for chunked datasets,
``get_offset`` / ``get_storage_size`` for contiguous ones). Datasets are split into several
chunks (the chunk target is lowered for the test) and include a contiguous 0-d dataset,
which carries no Fletcher32 checksum and relies on its sha256 alone.
"""

from __future__ import annotations

import random

import h5py
import numpy as np
import pytest

from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products import hdf5io
from morfeo_calib.products.hdf5io import read_product
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.store import Store

N_FLIPS = 150


@pytest.fixture(autouse=True)
def _test_store_type():
    from tests.product_types import register_test_store, unregister_test_store

    register_test_store()
    yield
    unregister_test_store()


def _payload_ranges(path) -> dict[str, list[tuple[int, int]]]:
    """Dataset name → [(byte offset, length)] of its stored payload in the file."""
    out = {}
    with h5py.File(path, "r") as f:
        for name in hdf5io.dataset_names(f):
            dsid = f[name].id
            if f[name].chunks is None:
                out[name] = [(dsid.get_offset(), dsid.get_storage_size())]
            else:
                infos = [dsid.get_chunk_info(i) for i in range(dsid.get_num_chunks())]
                out[name] = [(c.byte_offset, c.size) for c in infos]
    return out


@pytest.fixture
def stored(tmp_path, monkeypatch):
    monkeypatch.setattr(hdf5io, "CHUNK_TARGET_BYTES", 16 * 1024)
    rng = np.random.default_rng(11)
    datasets = {
        "D": Dataset(rng.standard_normal((120, 100)), "rad/m", ("slope", "mode")),
        "blocks/LGSWFS1/M4/D": Dataset(
            (rng.standard_normal((64, 50)) + 1j * rng.standard_normal((64, 50))).astype(
                np.complex64
            ),
            "rad/m",
            ("slope", "mode"),
        ),
        "counts": Dataset(
            rng.integers(-999, 999, (3, 40, 50), dtype=np.int16), "1", ("a", "b", "c")
        ),
        "valid": Dataset(rng.random(40000) > 0.3, "1", ("subaperture",)),
        "gain": Dataset(np.float64(0.42), "1", ()),
    }
    product = Product("test_store", "flipme", datasets, "2" * 64, {}, {}, {"elevation_deg": 45.0})
    store = Store(tmp_path / "store")
    path = store.write(product)
    return store, path


def test_every_single_bit_flip_in_a_payload_is_detected(stored):
    store, path = stored
    ranges = _payload_ranges(path)
    assert len(ranges["D"]) > 1 and len(ranges["valid"]) > 1 and len(ranges["gain"]) == 1
    pristine = path.read_bytes()
    rng = random.Random(7)
    names = sorted(ranges)
    hit = dict.fromkeys(names, 0)
    for flip in range(N_FLIPS):
        name = names[flip % len(names)]  # every dataset gets its share of flips
        offset, size = rng.choice(ranges[name])
        byte, bit = offset + rng.randrange(size), rng.randrange(8)
        data = bytearray(pristine)
        data[byte] ^= 1 << bit
        path.write_bytes(bytes(data))
        problems = store.verify()
        flagged = {p.dataset for p in problems}
        assert name in flagged, f"flip {flip}: bit {bit} of byte {byte} in {name!r} missed"
        assert all(p.path == str(path) for p in problems)
        with pytest.raises(ProductIntegrityError, match=f"dataset '{name}'"):
            read_product(path)
        hit[name] += 1
        if flip % 25 == 0:  # no false positives on the intact file
            path.write_bytes(pristine)
            assert store.verify() == []
            read_product(path)
    assert min(hit.values()) >= N_FLIPS // len(names)
    path.write_bytes(pristine)
    assert store.verify() == []


def _reader_view(product) -> dict:
    """Everything a reader of the product gets: attributes, and each dataset's bytes."""
    return {
        "fields": [
            product.product,
            product.key,
            product.config_sha256,
            product.config_slice,
            product.inputs,
            product.conditions,
            product.metadata,
            product.provenance,
        ],
        "datasets": {
            n: (d.units, d.dims, d.data.dtype.str, d.data.shape, d.data.tobytes())
            for n, d in sorted(product.datasets.items())
        },
    }


def test_bit_flips_anywhere_in_the_file_are_detected_or_invisible(stored):
    """Issue 20: 150 flips at random offsets of the whole file (superblock, object headers,
    attribute heaps, B-trees, payloads, free space). Each flip that changes what a reader
    gets is reported by verify, and nothing but ProductIntegrityError ever escapes."""
    store, path = stored
    key = "flipme"
    pristine_bytes = path.read_bytes()
    pristine = _reader_view(store.read(key))
    rng = random.Random(20)
    detected = invisible = 0
    for flip in range(N_FLIPS):
        byte, bit = rng.randrange(len(pristine_bytes)), rng.randrange(8)
        data = bytearray(pristine_bytes)
        data[byte] ^= 1 << bit
        path.write_bytes(bytes(data))
        problems = store.verify()  # must not raise
        try:
            view = _reader_view(store.read(key))
        except ProductIntegrityError:
            view = None
        if problems:
            detected += 1
            continue
        assert view == pristine, f"flip {flip} (bit {bit} of byte {byte}): silent change"
        invisible += 1
    path.write_bytes(pristine_bytes)
    assert store.verify() == []
    assert detected + invisible == N_FLIPS and detected > N_FLIPS // 2, (detected, invisible)


@pytest.mark.parametrize(
    ("obj", "attr", "value"),
    [
        ("/", "metadata", '{"n_slopes":150}'),
        ("/", "config_slice", '{"n_subap":8}'),
        ("/", "conditions", '{"elevation_deg":46.0}'),
        ("/", "inputs", '{"pupil":"x"}'),
        ("/", "software_version", "0.0.0"),
        ("D", "units", "rad"),
        ("D", "dims", '["mode","slope"]'),
        ("D", "sha256", "0" * 64),
    ],
)
def test_every_consumed_attribute_is_under_a_checksum(stored, obj, attr, value):
    """Issue 20: a one-bit flip of a root attribute (``n_slopes`` 152 → 150 in
    ``metadata``) or of a dataset's ``units``/``dims`` passed verify and was consumed."""
    store, path = stored
    with h5py.File(path, "r+") as f:  # HDF5 rewrites the attribute consistently
        f[obj].attrs[attr] = value
    problems = store.verify()
    assert any("header checksum mismatch" in p.message for p in problems), problems
    with pytest.raises(ProductIntegrityError, match="checksum|catalog"):
        store.read("flipme", verify=False)
    assert store.check("flipme"), "the cheap check of a cached product misses it"


def test_extra_root_attribute_is_detected(stored):
    store, path = stored
    with h5py.File(path, "r+") as f:
        f.attrs["git_sha"] = "f" * 40  # consumed as provenance
    assert any("header checksum" in p.message for p in store.verify())


def test_reshaped_dataset_with_the_same_bytes_is_detected(stored):
    """A dataspace change keeping the bytes (120×100 → 100×120) leaves the payload sha256
    intact: the header checksum covers the shapes."""
    store, path = stored
    with h5py.File(path, "r+") as f:
        d = f["D"][()]
        attrs = dict(f["D"].attrs)
        del f["D"]
        f["D"] = d.reshape(100, 120)
        for k, v in attrs.items():
            f["D"].attrs[k] = v
    assert any("header checksum" in p.message for p in store.verify())
