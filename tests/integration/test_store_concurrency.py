"""Acceptance (c): two writer processes into one store leave a consistent catalog.

Each writer (this file run as a script) writes its own products — mostly small ones, so
catalog updates from the two processes interleave densely, plus a multi-MB one — and both
write the same two shared keys with identical data. Afterwards the catalog lists every
product exactly once and every product verifies.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

N_OWN = 12
SHARED = ("shared-0", "shared-1")


@pytest.fixture(autouse=True)
def _test_store_type():
    from tests.product_types import register_test_store, unregister_test_store

    register_test_store()
    yield
    unregister_test_store()


def _product(key: str, seed: int, big: bool = False):
    from morfeo_calib.products.product import Dataset, Product

    rng = np.random.default_rng(seed)
    shape = (1024, 512) if big else (48, 32)
    return Product(
        product="test_store",
        key=key,
        datasets={
            "R": Dataset(rng.standard_normal(shape).astype(np.float32), "m/rad", ("mode", "slope")),
            "meta/weights": Dataset(rng.random(32), "1", ("slope",)),
        },
        config_sha256="1" * 64,
        config_slice={"seed": seed},
        inputs={},
        conditions={"elevation_deg": float(seed % 90)},
    )


def _writer(root: str, wid: int) -> None:
    """Child process: wait for 'go' on stdin, then write this writer's products."""
    from morfeo_calib.products import registry

    # run as a script: the loose test type of tests/product_types.py, registered here
    registry.register(registry.ProductType("test_store", 1, "store test (child process)"))
    from morfeo_calib.products.store import Store

    store = Store(root)
    print("ready", flush=True)
    assert sys.stdin.readline().strip() == "go"
    for j in range(N_OWN):
        store.write(_product(f"w{wid}-{j:02d}", 100 * wid + j, big=(j == N_OWN // 2)))
        if j % 4 == 0:
            for s, key in enumerate(SHARED):
                store.write(_product(key, 7 + s))
    print("done", flush=True)


def test_two_concurrent_writers_leave_a_consistent_catalog(tmp_path):
    from morfeo_calib.products.hdf5io import array_sha256
    from morfeo_calib.products.store import Store

    root = tmp_path / "store"
    Store(root)
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, str(root), str(wid)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for wid in (1, 2)
    ]
    for p in procs:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
    for p in procs:  # release both at once
        p.stdin.write("go\n")
        p.stdin.flush()
    for p in procs:
        out, err = p.communicate(timeout=1800)  # hang guard, not a threshold
        assert p.returncode == 0 and out.strip() == "done", err

    store = Store(root)
    expected = {f"w{w}-{j:02d}" for w in (1, 2) for j in range(N_OWN)} | set(SHARED)
    entries = store.entries()
    assert sorted(e.key for e in entries) == sorted(expected)
    assert store.verify() == []
    assert store.orphans() == []
    assert list(root.rglob(".*.tmp")) == []
    for e in entries:
        p = store.read(e.key)
        assert p.conditions == e.conditions
        assert e.conditions["elevation_deg"] == p.config_slice["seed"] % 90
        assert e.datasets == {n: array_sha256(d.data) for n, d in p.datasets.items()}
    for s, key in enumerate(SHARED):
        ref = _product(key, 7 + s)
        assert store.entry(key).datasets == {
            n: array_sha256(d.data) for n, d in ref.datasets.items()
        }


if __name__ == "__main__":
    _writer(sys.argv[1], int(sys.argv[2]))
