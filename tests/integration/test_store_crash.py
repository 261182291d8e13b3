"""Acceptance (a): a writer killed with SIGKILL at random points never breaks the store.

The child (this file run as a script) rewrites products with multi-MB datasets in a loop,
cycling over a few keys with new data every time, so kills land while an HDF5 file is
being written, fsynced or renamed and while the catalog is being rewritten. After each
kill: every catalogued product verifies against its file and its catalog entry, every file
under a final name reads and verifies, stale temporaries are cleaned when the store is
opened, and the next write completes.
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
N_KEYS = 3


def _product(key: str, i: int, base: np.ndarray, aux: np.ndarray):
    from morfeo_calib.products.product import Dataset, Product

    return Product(
        product="interaction",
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


def _writer(root: str, seed: int) -> None:
    """Child process: write products forever (until killed)."""
    from morfeo_calib.products.store import Store

    store = Store(root)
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
        proc = subprocess.Popen(
            [sys.executable, __file__, str(root), str(trial)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            ready = proc.stdout.readline().strip()
            assert ready == "ready", proc.stderr.read()
            time.sleep(rng.uniform(0.0, 0.3))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            proc.stdout.close()
            stderr = proc.stderr.read()
            proc.stderr.close()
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
    keys = {e.key for e in Store(root).entries()}
    assert "after-kill" in keys
    # A kill during the rewrite of a key drops that key's entry first (by design: the
    # catalog never lists a file being replaced), so at most one rotating key is absent,
    # and then only as a complete orphan file that the next write lists again.
    assert len(keys & {f"k{i}" for i in range(N_KEYS)}) >= N_KEYS - 1, keys
    # the kills did land mid-write (the store survives them by construction, not by luck)
    assert seen_tmp["product"] >= 3, seen_tmp


if __name__ == "__main__":
    _writer(sys.argv[1], int(sys.argv[2]))
