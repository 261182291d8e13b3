"""Shared fixtures: the two shipped configurations and a YAML mutation helper."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "data" / "configs"
MINI = CONFIGS / "mini.yaml"
MORFEO = CONFIGS / "morfeo.yaml"


@pytest.fixture(scope="session")
def mini_path() -> Path:
    return MINI


@pytest.fixture(scope="session")
def morfeo_path() -> Path:
    return MORFEO


@pytest.fixture(scope="session")
def mini_cfg():
    from morfeo_calib.config import load_config

    return load_config(MINI)


@pytest.fixture(scope="session")
def morfeo_cfg():
    from morfeo_calib.config import load_config

    return load_config(MORFEO)


def mutated_yaml(path: Path, mutate) -> str:
    """The YAML text of ``path`` after ``mutate(data)`` edits the parsed mapping in place."""
    data = yaml.safe_load(path.read_text())
    mutate(data)
    return yaml.safe_dump(data, sort_keys=False)
