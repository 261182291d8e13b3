"""Issue 30: a build under a file-size limit (RLIMIT_FSIZE) died with SIGSEGV and a
traceback (HDF5 crashes flushing a file past the limit). Now: exit 5, one ``error:``
line naming the file and the limit, nothing partial left; the products that fit are
built and catalogued, and a later build without the limit completes the store."""

from __future__ import annotations

import resource
import subprocess

from morfeo_calib.products import registry
from morfeo_calib.products.hdf5io import _file_size_bound, root_attributes
from morfeo_calib.products.store import Store
from tests.conftest import MINI
from tests.integration.test_cli_config import EXE, HANG_GUARD_S

STAGES = ("temporal_filters", "modal_bases")  # dependency order: temporal_filters first


def _build(store, limit: int | None) -> subprocess.CompletedProcess:
    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    args = [EXE, "build", *STAGES, "--config", str(MINI), "--store", str(store)]
    return subprocess.run(args, capture_output=True, text=True, timeout=HANG_GUARD_S,
                          preexec_fn=limited if limit else None)  # fmt: skip


def _files(store) -> list[str]:
    return sorted(p.name for p in store.rglob("*") if p.is_file())


def _bounds(store) -> dict[str, int]:
    st = Store(store)
    out = {}
    for e in st.entries():
        p = st.read(e.key, verify=False)
        out[e.product] = _file_size_bound(
            p, root_attributes(p, registry.get(e.product).schema_version)
        )
    return out  # fmt: skip


def test_a_build_past_the_file_size_limit_exits_5_with_one_line(tmp_path):
    reference = tmp_path / "ref"
    assert _build(reference, None).returncode == 0
    bounds = _bounds(reference)
    limit = bounds["temporal_filters"] + 1  # the first product fits, the second not
    assert bounds["modal_basis"] > limit

    store = tmp_path / "s"
    r = _build(store, limit)
    assert r.returncode == 5, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr + r.stdout
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "file-size limit" in errors[0] and "modal_basis" in errors[0]
    st = Store(store)
    assert [e.product for e in st.entries()] == ["temporal_filters"]
    assert st.verify() == [] and not [f for f in _files(store) if f.endswith(".tmp")]
    assert len([f for f in _files(store) if f.endswith(".h5")]) == 1

    r = _build(store, None)
    assert r.returncode == 0 and "1 built, 1 up to date" in r.stdout, r.stderr
    assert st.verify() == []


def test_a_limit_below_any_product_leaves_an_empty_store(tmp_path):
    store = tmp_path / "s"
    r = _build(store, 20_000)
    assert r.returncode == 5 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.stderr.startswith("error:") and len(r.stderr.strip().splitlines()) == 1
    assert Store(store).entries() == [] and not [
        f for f in _files(store) if f.endswith((".h5", ".tmp"))
    ]
