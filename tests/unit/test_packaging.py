"""Every package directory is listed in pyproject.toml (cli/ is mapped into the package)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_subpackage_is_listed():
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {"morfeo_calib", "morfeo_calib.cli"} | {
        "morfeo_calib." + p.parent.name for p in (ROOT / "morfeo_calib").glob("*/__init__.py")
    }
    assert found == listed
