"""Issue 30: ``build`` trusted a cached product whose payload had a flipped bit ("50 up
to date"). A cached product is trusted only when its file still has the size and
modification time recorded when it was written (else it is re-hashed whole), its header
checksum and catalog entry match; ``--verify-cache`` re-hashes every payload. A product
that fails is rebuilt, with a warning naming its file; the others stay up to date."""

from __future__ import annotations

import json
import os

import h5py
import pytest

from morfeo_calib.products.store import Store
from tests.conftest import MINI
from tests.integration.test_cli_edges import invoke
from tests.integration.test_store_bitflip import _payload_ranges

STAGES = ("temporal_filters", "modal_bases")  # two cheap stages, one product each


def _args(store) -> tuple[str, ...]:
    return ("build", *STAGES, "--config", str(MINI), "--store", str(store))


@pytest.fixture
def built(tmp_path):
    store = tmp_path / "s"
    r = invoke(*_args(store))
    assert r.returncode == 0 and "2 built" in r.stdout, r.stderr
    st = Store(store)
    [entry] = st.entries("modal_basis")
    return store, st, store / entry.path


def _flip_payload_byte(path) -> None:
    """One bit of the largest dataset's stored payload (the file keeps its size)."""
    ranges = _payload_ranges(path)
    with h5py.File(path, "r") as f:
        name = max(ranges, key=lambda n: f[n].nbytes)
    offset, length = ranges[name][0]
    with open(path, "r+b") as fh:
        fh.seek(offset + length // 2)
        byte = fh.read(1)[0]
        fh.seek(offset + length // 2)
        fh.write(bytes([byte ^ 0x10]))


def test_a_flipped_payload_bit_is_rebuilt_not_up_to_date(built):
    store, st, path = built
    size = path.stat().st_size
    _flip_payload_byte(path)
    assert path.stat().st_size == size
    r = invoke(*_args(store))
    assert r.returncode == 0, r.stderr
    assert "1 built, 1 up to date" in r.stdout
    assert "corrupt" in r.stderr and "modal_bases" in r.stderr and path.name in r.stderr
    assert "changed since written" in r.stderr and "checksum" in r.stderr, r.stderr
    assert st.verify() == []
    r = invoke(*_args(store))  # the rebuilt file is trusted again, without a re-hash
    assert "0 built, 2 up to date" in r.stdout and "re-hashed" not in r.stdout


def test_a_flip_under_a_forged_stamp_is_caught_by_verify_cache(built):
    """Size and time can be forged (``os.utime``): only the full check proves payloads."""
    store, st, path = built
    before = path.stat()
    _flip_payload_byte(path)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    r = invoke(*_args(store))
    assert "0 built, 2 up to date" in r.stdout  # the documented limit of the cheap check
    r = invoke(*_args(store), "--verify-cache")
    assert r.returncode == 0 and "1 built, 1 up to date" in r.stdout
    assert "checksum" in r.stderr and path.name in r.stderr
    assert st.verify() == []


def test_an_intact_file_that_was_touched_is_rehashed_once_and_trusted(built):
    store, st, path = built
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
    r = invoke(*_args(store))
    assert "0 built, 2 up to date" in r.stdout and "1 cached product changed" in r.stdout
    r = invoke(*_args(store))
    assert "0 built, 2 up to date" in r.stdout and "changed" not in r.stdout


def test_entries_written_without_a_stamp_are_rehashed_and_then_stamped(built):
    """A catalog written before the stamps: each file is verified whole once (a flip in
    it is caught although its modification time looks untouched), then stamped."""
    store, st, path = built
    before = path.stat()
    _flip_payload_byte(path)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    catalog = store / "catalog.json"
    doc = json.loads(catalog.read_text())
    for e in doc["entries"].values():
        del e["file_size"], e["file_mtime_ns"]
    catalog.write_text(json.dumps(doc))
    r = invoke(*_args(store))
    assert r.returncode == 0 and "1 built, 1 up to date" in r.stdout, r.stdout + r.stderr
    assert "1 cached product changed" in r.stdout  # the intact one, re-hashed
    assert "no size and modification time recorded" in r.stderr
    assert all(e.stamp is not None for e in st.entries())
    assert st.verify() == []
