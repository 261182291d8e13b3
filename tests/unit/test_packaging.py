"""Packaging: every package directory is listed (cli/ and the data folders are mapped into
the package), and a wheel built from the tree carries the configurations, the schemas,
``py.typed`` and the licence, with an SPDX licence string (no deprecated table form)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from morfeo_calib.config.shipped import shipped_config, shipped_configs
from morfeo_calib.errors import MorfeoError

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
DATA_PACKAGES = {"morfeo_calib.configs": "data/configs", "morfeo_calib.schemas": "schemas"}


def test_every_subpackage_is_listed():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {"morfeo_calib", "morfeo_calib.cli", *DATA_PACKAGES} | {
        "morfeo_calib." + p.parent.name for p in (ROOT / "morfeo_calib").glob("*/__init__.py")
    }
    assert found == listed
    dirs = PYPROJECT["tool"]["setuptools"]["package-dir"]
    assert {k: dirs[k] for k in DATA_PACKAGES} == DATA_PACKAGES


def test_licence_is_an_spdx_string():
    project = PYPROJECT["project"]
    assert project["license"] == "BSD-3-Clause"  # a string: the table form is deprecated
    assert (ROOT / "LICENSE").read_text().startswith("BSD 3-Clause License")
    assert (ROOT / "morfeo_calib" / "py.typed").is_file()


def test_shipped_configs_are_the_checkout_ones():
    found = shipped_configs()
    assert set(found) == {p.stem for p in (ROOT / "data" / "configs").glob("*.yaml")}
    assert shipped_config("mini").read_bytes() == (ROOT / "data/configs/mini.yaml").read_bytes()
    with pytest.raises(MorfeoError, match="known: mini, morfeo"):
        shipped_config("nope")


def test_wheel_carries_data_and_no_deprecation(tmp_path):
    # --no-build-isolation: the test extra pins the setuptools that understands the SPDX
    # string, so the build needs no download
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation",
         "-w", str(tmp_path), str(ROOT)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    log = r.stdout + r.stderr
    assert "deprecat" not in log.lower(), log[-3000:]
    (wheel,) = tmp_path.glob("morfeo_calib-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for need in (
        "morfeo_calib/py.typed",
        "morfeo_calib/configs/mini.yaml",
        "morfeo_calib/configs/morfeo.yaml",
        "morfeo_calib/schemas/config.schema.json",
        "morfeo_calib/schemas/products.json",
        "morfeo_calib/cli/app.py",
    ):
        assert need in names, need
    assert any(n.endswith("licenses/LICENSE") for n in names)
