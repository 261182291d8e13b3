"""Acceptance (a): a writer killed with SIGKILL at any point never breaks the store.

The child (this file run as a script) rewrites products with multi-MB datasets in a loop,
cycling over a few keys with new data every time. Where it dies is chosen, not left to the
scheduler: in the first trials the child parks itself right after its n-th ``os.fsync`` (the
product's temporary file written but not renamed, the file renamed but not catalogued,
the catalog's temporary written but not replaced, …) and is killed there; in the others
it is killed after a random delay. After each kill: every catalogued product verifies
against its file and its catalog entry, every file under a final name reads and verifies,
stale temporaries are cleaned when the store is opened, and the next write completes.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

TRIALS = 24
PARKED = 18
N_KEYS = 3


@pytest.fixture(autouse=True)
def _test_store_type():
    from tests.product_types import register_test_store, unregister_test_store

    register_test_store()
    yield
    unregister_test_store()


def _product(key: str, i: int, base: np.ndarray, aux: np.ndarray):
    from morfeo_calib.products.product import Dataset, Product

    return Product(
        product="test_store",
        key=key,
        datasets={
            "D": Dataset(base * (i + 1), "rad/m", ("slope", "mode")),
            "blocks/LGSWFS1/M4/C": Dataset(aux * (i + 1), "rad/m", ("slope", "mode")),
            "valid": Dataset(np.arange(4096) % (i + 2) == 0, "1", ("subaperture",)),
        },
        config_sha256="0" * 64,
        config_slice={"iteration": i},
        inputs={},
        conditions={"elevation_deg": 30.0 + 10 * (i % N_KEYS)},
    )


def _park_after_fsync(n: int) -> None:
    """Make the ``n``-th ``os.fsync`` of this process announce itself and wait to be killed."""
    import os

    real = os.fsync
    count = [0]

    def fsync(fd):
        real(fd)
        count[0] += 1
        if count[0] == n:
            print("parked", flush=True)
            time.sleep(600)

    os.fsync = fsync


def _writer(root: str, seed: int, park_at: int) -> None:
    """Child process: write products forever (until killed)."""
    from morfeo_calib.products import registry

    # run as a script: the loose test type of tests/product_types.py, registered here
    registry.register(registry.ProductType("test_store", 1, "store test (child process)"))
    from morfeo_calib.products.store import Store

    store = Store(root)  # opening (or creating) the store is not part of the count
    if park_at > 0:
        _park_after_fsync(park_at)
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((512, 1024))  # 4 MiB float64
    aux = (rng.standard_normal((256, 512)) + 1j * rng.standard_normal((256, 512))).astype(
        np.complex64
    )  # 1 MiB
    print("ready", flush=True)
    i = 0
    while True:
        store.write(_product(f"k{i % N_KEYS}", i, base, aux))
        i += 1


def _check_store(root: Path) -> None:
    from morfeo_calib.products.hdf5io import read_product, verify_file
    from morfeo_calib.products.store import Store

    store = Store(root)  # parses the catalog (a torn catalog would raise) and cleans tmp
    assert list(root.rglob(".*.tmp")) == [], "stale temporaries survived Store()"
    assert store.verify() == []
    for path in sorted((root / "products").glob("*/*.h5")):
        product = read_product(path, verify=True)
        assert verify_file(path) == []
        assert path.name == f"{product.key}.h5"


@pytest.mark.slow
def test_sigkill_at_random_points_never_breaks_the_store(tmp_path):
    from morfeo_calib.products.store import Store

    root = tmp_path / "store"
    rng = random.Random(20240611)
    seen_tmp = {"product": 0, "catalog": 0}
    for trial in range(TRIALS):
        # the first PARKED trials park at a chosen fsync (1..18 covers every window of
        # the first writes; the store's state, hence each window, is then deterministic),
        # the last ones are killed after a random delay
        park_at = 1 + (trial * 5) % 18 if trial < PARKED else 0
        proc = subprocess.Popen(
            [sys.executable, __file__, str(root), str(trial), str(park_at)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            ready = proc.stdout.readline().strip()
            parked = proc.stdout.readline().strip() if park_at and ready == "ready" else ""
            if not park_at:
                time.sleep(rng.uniform(0.0, 0.3))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            proc.stdout.close()
            stderr = proc.stderr.read()
            proc.stderr.close()
        assert ready == "ready" and parked == ("parked" if park_at else ""), (ready, stderr)
        assert proc.returncode == -signal.SIGKILL, stderr
        for tmp in root.rglob(".*.tmp"):
            seen_tmp["catalog" if tmp.parent == root else "product"] += 1
        _check_store(root)
        # the next write completes and everything still verifies
        store = Store(root)
        base = np.full((64, 32), float(trial))
        store.write(_product("after-kill", trial, base, base.astype(np.complex64)))
        assert store.has("after-kill")
        assert store.verify() == []
    final = Store(root)
    keys = {e.key for e in final.entries()}
    assert "after-kill" in keys
    # A kill during the rewrite of a key drops that key's entry first (by design: the
    # catalog never lists a file being replaced): a rotating key absent from the catalog
    # is at most a complete orphan file (verified above), and the next write lists it.
    orphans = {p.stem for p in final.orphans()}
    for k in {f"k{i}" for i in range(N_KEYS)} - keys:
        path = final.path_for("interaction", k)
        assert not path.exists() or k in orphans, (k, keys, orphans)
    base = np.zeros((8, 8))
    for k in {f"k{i}" for i in range(N_KEYS)} - keys:
        final.write(_product(k, 0, base, base.astype(np.complex64)))
        assert final.has(k)
    assert final.verify() == []
    # the kills did land mid-write (parked right after a product's temporary was
    # fsynced, before its rename; deterministic: the parked trials come first)
    assert seen_tmp["product"] >= 3, seen_tmp


if __name__ == "__main__":
    _writer(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
