"""``morfeo-calib build`` and ``run`` end to end on mini.yaml."""

from __future__ import annotations

import json
import re
import shutil

from tests.conftest import MINI
from tests.integration.test_cli_config import run


def test_dry_run_writes_nothing(tmp_path):
    store = tmp_path / "store"
    r = run("build", "--config", str(MINI), "--store", str(store), "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "Build plan" in r.stdout and "to build" in r.stdout
    assert not store.exists()


def test_run_builds_verifies_and_is_incremental(gate_store, tmp_path):
    """``run`` on a store that holds the gate's products (a copy of the session's gate
    store: the cold build of those is the fixture's, through the same pipeline) builds
    the rest — the degraded chain, the slope-space matrices, … —, verifies the store and
    ends with the gate."""
    store = tmp_path / "store"
    shutil.copytree(gate_store.root, store)
    r = run("run", "--config", str(MINI), "--store", str(store))
    assert r.returncode == 0, r.stderr + r.stdout
    built = re.search(r"(\d+) built, (\d+) up to date", r.stdout)
    assert built and int(built[1]) > 0 and int(built[2]) > 0, r.stdout
    assert "verified" in r.stdout
    cat = json.loads((store / "catalog.json").read_text())
    assert cat  # products were catalogued
    r2 = run("build", "--config", str(MINI), "--store", str(store))
    assert r2.returncode == 0 and "0 built" in r2.stdout
    r3 = run("build", "--config", str(MINI), "--store", str(store), "--dry-run")
    assert "0 to build" in r3.stdout


def test_elevation_grid_and_bad_grid(tmp_path):
    store = tmp_path / "store"
    r = run(
        "build",
        "--config",
        str(MINI),
        "--store",
        str(store),
        "--elevations",
        "40:60:10",
        "--dry-run",
    )
    assert r.returncode == 0, r.stderr
    r = run("build", "--config", str(MINI), "--store", str(store), "--elevations", "60:40")
    assert r.returncode == 2 and "START:STOP:STEP" in r.stderr
    assert "Traceback" not in r.stderr


def test_unknown_stage_is_a_usage_error(tmp_path):
    r = run("build", "nope", "--config", str(MINI), "--store", str(tmp_path / "s"))
    assert r.returncode == 2 and "unknown stage 'nope'" in r.stderr


def test_two_concurrent_builds_leave_a_consistent_catalog(tmp_path):
    import subprocess

    from morfeo_calib.products.store import Store
    from tests.integration.test_cli_config import EXE

    store = tmp_path / "store"
    args = [
        EXE,
        "build",
        "temporal_filters",
        "modal_bases",
        "interaction",
        "--config",
        str(MINI),
        "--store",
        str(store),
    ]
    procs = [
        subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=1800)  # hang guard, not a threshold
        assert p.returncode == 0, err
    st = Store(store)
    assert st.verify() == []
    assert sorted(e.product for e in st.entries()) == [
        "interaction",
        "modal_basis",
        "temporal_filters",
    ]
    assert st.orphans() == []
