"""Issue 20: every failure class with its documented exit code and one line, never a
traceback; numeric arguments checked; OS errors are not "validation failed" (1)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from tests.conftest import MINI
from tests.integration.test_cli_config import EXE, run


def invoke(*args: str) -> subprocess.CompletedProcess:
    """In process (fast): the CLI's exit code and output, as ``run`` gives them."""
    r = CliRunner().invoke(app, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return subprocess.CompletedProcess(args, r.exit_code, r.stdout, r.stderr)


def _one_error_line(r: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in r.stderr + r.stdout
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, r.stderr
    return errors[0]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("build", "--elevation", "nan"), "elevation nan"),
        (("build", "--elevation", "inf"), "elevation inf"),
        (("build", "--elevations", "30:80:nan"), "finite"),
        (("build", "--elevations", "nan:80:1"), "finite"),
        (("build", "--elevations", "30:80:0.001"), "bound of 1000"),
        (("validate", "--steps", "0"), "--steps 0"),
        (("validate", "--steps", "-1"), "--steps -1"),
        (("validate", "--seed", "-1"), "--seed -1"),
        (("validate", "--elevation", "nan"), "--elevation nan"),
    ],
)
def test_numeric_arguments_are_checked(tmp_path, args, needle):
    extra = ("--dry-run",) if args[0] == "build" else ()
    r = invoke(*args, "--config", str(MINI), "--store", str(tmp_path / "s"), *extra)
    assert r.returncode == 2, r.stderr
    assert needle in _one_error_line(r)


def test_steps_too_large_for_an_int_is_a_usage_error(tmp_path):
    r = invoke("validate", "--config", str(MINI), "--store", str(tmp_path), "--steps", "1e12")
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.parametrize("zenith", ["95", "nan", "-1"])
def test_config_show_zenith_is_checked(zenith):
    r = invoke("config", "show", str(MINI), "--zenith", zenith)
    assert r.returncode == 2 and "--zenith" in _one_error_line(r)


def test_store_pointing_at_a_file_is_a_usage_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for args in (
        ("build", "--config", str(MINI), "--store", str(f)),
        ("build", "--config", str(MINI), "--store", str(f), "--dry-run"),
        ("validate", "--config", str(MINI), "--store", str(f)),
        ("store", "verify", "--store", str(f)),
    ):
        r = invoke(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "not a directory" in _one_error_line(r)


def test_report_that_is_a_directory_is_refused_before_the_gate(tmp_path):
    store = tmp_path / "s"
    store.mkdir()
    (store / "catalog.json").write_text(
        json.dumps({"format": "morfeo_calib.catalog", "version": 1, "entries": {}})
    )
    r = invoke("validate", "--config", str(MINI), "--store", str(store), "--report", str(tmp_path))
    assert r.returncode == 2 and "is a directory" in _one_error_line(r)


def test_memory_budget_is_enforced_before_anything_runs(tmp_path):
    text = MINI.read_text().replace(
        "  n_workers: 2\n", "  n_workers: 2\n  memory_limit_gib: 1.0e-4\n"
    )
    cfg = tmp_path / "small.yaml"
    cfg.write_text(text)
    store = tmp_path / "s"
    r = invoke("build", "--config", str(cfg), "--store", str(store))
    assert r.returncode == 2
    line = _one_error_line(r)
    assert "stage '" in line and "GiB" in line and "compute.memory_limit_gib" in line
    assert not list(store.glob("products/*/*.h5"))


def test_fine_dm_pitch_plan_is_refused_by_the_memory_budget(tmp_path):
    """Issue 20: a DM pitch of 0.01 m planned 6494 GiB and build started allocating."""
    old = "{name: M4,  conjugation_m: 600,   pitch_m: 0.8"
    text = MINI.read_text().replace(old, "{name: M4,  conjugation_m: 600,   pitch_m: 0.01")
    cfg = tmp_path / "fine.yaml"
    cfg.write_text(text)
    r = invoke("build", "--config", str(cfg), "--store", str(tmp_path / "s"), "--dry-run")
    assert r.returncode == 2 and "memory budget" in _one_error_line(r)


def _read_only_dir(tmp_path):
    """A directory nothing can be written into (read-only tmpfs as root, else chmod)."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(d)], capture_output=True
        )
        if r.returncode != 0:
            pytest.skip("cannot mount a read-only tmpfs")
    else:
        d.chmod(0o555)
    return d


def test_read_only_store_is_an_os_error_not_a_validation_failure(tmp_path):
    d = _read_only_dir(tmp_path)
    try:
        r = run("build", "temporal_filters", "--config", str(MINI), "--store", str(d / "s"))
        assert r.returncode == 5, r.stderr
        _one_error_line(r)
        r = run(
            "validate",
            "--config",
            str(MINI),
            "--store",
            str(tmp_path / "nostore"),
            "--report",
            str(d / "r.json"),
        )
        assert r.returncode == 5, r.stderr
        assert "cannot write there" in _one_error_line(r)
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", str(d)], check=False)


def test_disk_full_is_one_line_and_exit_5(tmp_path):
    """Issue 20: disk full killed build with SIGSEGV after an h5py RuntimeError. A small
    tmpfs as root; the free-space check refuses before HDF5 meets the full disk."""
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    d = tmp_path / "full"
    d.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)]).returncode:
        pytest.skip("cannot mount a tmpfs")
    try:
        r = run("build", "--config", str(MINI), "--store", str(d / "s"))
        assert r.returncode == 5, (r.returncode, r.stderr[-2000:])
        assert "free space" in _one_error_line(r)
        assert not [p for p in (d / "s").rglob("*.tmp")]
    finally:
        subprocess.run(["umount", str(d)], check=False)


def test_build_rechecks_cached_products_and_records_a_manifest(tmp_path):
    """Issue 20: a truncated cached product stayed "up to date" while verify failed."""
    import h5py

    from morfeo_calib.config import load_config
    from morfeo_calib.config.loader import config_sha256
    from morfeo_calib.products.store import Store

    store = tmp_path / "s"
    args = ("build", "temporal_filters", "--config", str(MINI), "--store", str(store))
    r = invoke(*args)
    assert r.returncode == 0, r.stderr
    st = Store(store)
    [e] = st.entries()
    assert st.manifest_path(config_sha256(load_config(MINI))).is_file()
    path = store / e.path
    pristine = path.read_bytes()
    path.write_bytes(pristine[: len(pristine) // 2])  # truncated
    r = invoke(*args)
    assert r.returncode == 0 and "1 built" in r.stdout
    assert "corrupt" in r.stderr and str(path) in r.stderr
    assert st.verify() == []
    # a payload change under an intact header: caught by the file's changed modification
    # time (issue 30; a forged one: tests/integration/test_build_cache_trust.py)
    with h5py.File(path, "r+") as f:
        name = next(n for n in _datasets(f) if f[n].dtype.kind == "f" and f[n].size)
        f[name][...] = f[name][()] * 2 + 1
    r = invoke(*args)
    assert r.returncode == 0 and "1 built" in r.stdout and "sha256 mismatch" in r.stderr
    assert st.verify() == []


def _datasets(f):
    import h5py

    out = []
    f.visititems(lambda n, o: out.append(n) if isinstance(o, h5py.Dataset) else None)
    return out


def test_help_keeps_units_lists_stages_and_exit_codes():
    r = invoke("build", "--help")
    assert "Elevation [deg]" in r.stdout and "START:STOP:STEP [deg]" in r.stdout
    assert "Stages (dependency order): temporal_filters" in r.stdout
    assert "command_matrix" in r.stdout
    r = invoke("--help")
    text = " ".join(r.stdout.split())  # help is wrapped to the terminal
    assert "Exit codes:" in text and "3 product integrity error" in text
    assert "5 the operating system refused" in text


def test_version_imports_nothing_heavy():
    """``--version`` answers before numpy, h5py, pydantic are imported (counted, not
    timed)."""
    import sys

    code = (
        "import sys; from morfeo_calib.cli import main; sys.argv = ['morfeo-calib', "
        "'--version']; main(); print(sorted(m for m in ('numpy', 'h5py', 'pydantic', "
        "'typer', 'rich') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["morfeo-calib 0.1.0", "[]"]


def test_tables_are_not_cut_in_logs(tmp_path):
    """Not a terminal: ``store list`` showed 22 command matrices as
    ``{"elevation_deg":6…`` (rich assumed 80 columns)."""
    import numpy as np

    from morfeo_calib.products.product import Dataset, Product
    from morfeo_calib.products.store import Store

    st = Store(tmp_path / "s")
    conds = {"elevation_deg": 61.25, "lgs_validity": [True, False, True, True, True, True]}
    st.write(
        Product(
            "command_matrix",
            "k" * 64,
            {"Mc": Dataset(np.ones((2, 3)), "m/rad", ("dm_mode", "slope"))},
            "0" * 64,
            {},
            {},
            conds,
        )
    )
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    r = subprocess.run(
        [EXE, "store", "list", "--store", str(st.root)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    assert '{"elevation_deg":61.25,"lgs_validity":[true,false,true,true,true,true]}' in r.stdout
    r = invoke("store", "list", "--store", str(st.root), "--json")
    assert json.loads(r.stdout)[0]["conditions"] == conds
