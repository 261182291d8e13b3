"""Issue 30: a product that may not fit under the process's file-size limit is refused
before HDF5 opens anything (HDF5 crashes flushing a file past RLIMIT_FSIZE). The bound
on a product file's size is checked against the files HDF5 actually writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from morfeo_calib.products import hdf5io, registry
from morfeo_calib.products.file_limits import stored_bytes
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.store import Store


@pytest.fixture(autouse=True)
def _test_store_type():
    from tests.product_types import register_test_store, unregister_test_store

    register_test_store()
    yield
    unregister_test_store()


def _product(key: str, datasets: dict, metadata: dict | None = None) -> Product:
    return Product("test_store", key, datasets, "2" * 64, {}, {}, {"elevation_deg": 45.0},
                   metadata or {})  # fmt: skip


def _cases(rng) -> dict[str, Product]:
    f64 = rng.standard_normal
    return {
        "tiny": _product("tiny", {"g": Dataset(np.float64(0.5), "1", ())}),
        "one_matrix": _product("m", {"D": Dataset(f64((300, 200)), "rad/m", ("a", "b"))}),
        "edge_chunks": _product(  # rows of 1.5 chunks: each edge chunk is stored whole
            "e", {"D": Dataset(f64((3, 3 * 2**15)), "1", ("a", "b"))}
        ),
        "many_datasets": _product(
            "n",
            {
                f"blocks/W{i}/M{j}/D": Dataset(f64((8, 5)), "rad/m", ("a", "b"))
                for i in range(12)
                for j in range(6)
            },
        ),
        "mixed_types": _product(
            "x",
            {
                "c": Dataset(
                    (f64((64, 50)) + 1j * f64((64, 50))).astype(np.complex64), "1", ("a", "b")
                ),
                "i": Dataset(
                    rng.integers(-9, 9, (3, 40, 50), dtype=np.int16), "1", ("a", "b", "c")
                ),
                "v": Dataset(rng.random(40000) > 0.3, "1", ("s",)),
                "e": Dataset(np.zeros((0, 4)), "1", ("a", "b")),
            },
        ),  # fmt: skip
        "big_metadata": _product(
            "meta",
            {"D": Dataset(f64((10, 10)), "1", ("a", "b"))},
            {"table": [[float(x) for x in row] for row in f64((200, 50))]},
        ),
    }


@pytest.mark.parametrize("chunk_target", [hdf5io.CHUNK_TARGET_BYTES, 16 * 1024, 1024])
def test_the_file_size_bound_holds_for_the_files_hdf5_writes(tmp_path, monkeypatch, chunk_target):
    monkeypatch.setattr(hdf5io, "CHUNK_TARGET_BYTES", chunk_target)
    store = Store(tmp_path / "s")
    for name, product in _cases(np.random.default_rng(3)).items():
        attrs = hdf5io.root_attributes(product, registry.get(product.product).schema_version)
        bound = hdf5io._file_size_bound(product, attrs)
        size = store.write(product).stat().st_size
        assert size <= bound, (name, size, bound)
        payload = sum(d.data.nbytes for d in product.datasets.values())
        assert bound <= 1.1 * max(size, payload) + 2**20, (name, size, bound)  # not absurd


def test_edge_chunks_are_counted_whole():
    assert stored_bytes((3, 3 * 2**15), 8, (1, 2**16)) == 3 * 2 * 2**16 * 8
    assert stored_bytes((3, 7), 8, None) == 3 * 7 * 8


_CHILD = """
import json, resource, sys
sys.path.insert(0, {root!r})
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
import numpy as np
from tests.product_types import register_test_store
from morfeo_calib.errors import StoreIOError
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.store import Store
register_test_store()
d = {{"D": Dataset(np.random.default_rng(0).standard_normal((200, 200)), "1", ("a", "b"))}}
p = Product("test_store", "k", d, "2" * 64, {{}}, {{}}, {{"elevation_deg": 45.0}})
try:
    Store({store!r}).write(p)
    print(json.dumps({{"written": True}}))
except StoreIOError as exc:
    print(json.dumps({{"error": str(exc), "exit": exc.exit_code}}))
"""


@pytest.mark.parametrize("limit", [50_000, 300_000])
def test_a_product_above_the_file_size_limit_is_refused_before_hdf5_writes(tmp_path, limit):
    """In a child whose RLIMIT_FSIZE is below the product (320 kB of payload)."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    code = _CHILD.format(root=root, limit=limit, store=str(tmp_path / "s"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["exit"] == 5 and "file-size limit" in out["error"] and "k.h5" in out["error"]
    assert not [p for p in (tmp_path / "s").rglob("*") if p.is_file() and p.suffix != ".lock"
                and p.name != "catalog.json"]  # fmt: skip
    assert Store(tmp_path / "s").entries() == []
