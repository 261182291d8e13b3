"""Issue 30: a relative file path in a configuration means "next to the configuration",
not "relative to the working directory" (``ncpa.lgs_table_path``, a DM's
``influence.path``); absolute paths are kept; the LUT builds from another directory."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from morfeo_calib.config import load_config, parse_config
from morfeo_calib.config.paths import ConfigFile, _is_path, resolve_path
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.ncpa.measured import file_sha256
from morfeo_calib.ncpa.stage import build_lut
from tests.conftest import MINI, mutated_yaml


def _table(path):
    with h5py.File(path, "w") as f:
        f["elevation_deg"] = np.array([35.0, 55.0, 75.0])
        f["derotation_deg"] = np.arange(6) * 60.0
        f["sodium_altitude_m"] = np.array([88e3, 92e3])
        f["noll"] = np.asarray([5, 8])
        f["coefficients"] = 1e-8 * np.random.default_rng(0).standard_normal((3, 6, 2, 2))
    return path


def _config(folder, table_path: str, sha: str, influence: str | None = None):
    def edit(d):
        d["ncpa"].pop("lgs_terms", None)
        d["ncpa"].update(lgs_table_path=table_path, lgs_table_sha256=sha)
        if influence is not None:
            d["dms"][1]["influence"] = {"kind": "file", "path": influence}

    p = folder / "system.yaml"
    p.write_text(mutated_yaml(MINI, edit))
    return p


@pytest.mark.parametrize("rel", ["table.h5", "./table.h5", "../configs/table.h5"])
def test_relative_paths_are_resolved_against_the_configuration_folder(tmp_path, monkeypatch, rel):
    folder = tmp_path / "configs"
    folder.mkdir()
    table = _table(folder / "table.h5")
    cfg_file = _config(folder, rel, file_sha256(table), influence="ifs/m4.h5")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # where a cwd-relative reading would look
    cfg = load_config(cfg_file)
    assert cfg.ncpa.lgs_table_path == str(folder / rel)
    assert cfg.dms[1].influence.path == str(folder / "ifs" / "m4.h5")
    assert cfg.dms[0].influence.path is None  # a Gaussian DM: nothing to resolve
    # the LUT is read from the configuration's folder, whatever the working directory
    cfg = cfg.model_copy(update={"dms": load_config(MINI).dms})  # Gaussian DMs for the planes
    m2c = {d.name: np.zeros((plane_models(cfg)[d.name].n_actuators, d.n_modes)) for d in cfg.dms}
    lut = build_lut(cfg, m2c)
    with h5py.File(table) as f:
        np.testing.assert_array_equal(lut.coefficients[..., 0], f["coefficients"][..., 0])


def test_a_relative_config_path_gives_an_absolute_file_path(tmp_path, monkeypatch):
    folder = tmp_path / "c"
    folder.mkdir()
    table = _table(folder / "table.h5")
    _config(folder, "table.h5", file_sha256(table))
    monkeypatch.chdir(tmp_path)
    cfg = load_config("c/system.yaml")
    assert cfg.ncpa.lgs_table_path == str(table)  # absolute: the same file for any process


def test_absolute_and_home_paths_are_kept(tmp_path, monkeypatch):
    table = _table(tmp_path / "abs.h5")
    folder = tmp_path / "c"
    folder.mkdir()
    cfg = load_config(_config(folder, str(table), file_sha256(table)))
    assert cfg.ncpa.lgs_table_path == str(table)
    monkeypatch.setenv("HOME", str(tmp_path))
    cfg = load_config(_config(folder, "~/abs.h5", file_sha256(table)))
    assert cfg.ncpa.lgs_table_path == str(table)


def test_parsed_text_keeps_its_paths_and_unset_paths_change_nothing():
    cfg = parse_config(
        mutated_yaml(MINI, lambda d: d["ncpa"].update(lgs_table_path="t.h5",
                                                      lgs_table_sha256="0" * 64, lgs_terms=[])),
    )  # fmt: skip
    assert cfg.ncpa.lgs_table_path == "t.h5"
    base = load_config(MINI)
    assert base == parse_config(MINI.read_text())  # no path field set: the same model


def test_every_file_field_of_the_models_is_marked():
    """The configuration's file fields are exactly those typed ConfigFile (a new file
    field typed plain ``str`` would be read relative to the working directory)."""
    from pydantic import BaseModel

    from morfeo_calib.config.models import SystemConfig

    found, seen = set(), set()

    def walk(model: type[BaseModel], prefix: str) -> None:
        if model in seen:
            return
        seen.add(model)
        for name, info in model.model_fields.items():
            if _is_path(info.annotation):
                found.add(f"{model.__name__}.{name}")
            for t in _models_in(info.annotation):
                walk(t, f"{prefix}.{name}")

    walk(SystemConfig, "")
    assert found == {"InfluenceFunction.path", "NCPA.lgs_table_path"}
    assert _is_path(ConfigFile) and _is_path(ConfigFile | None) and not _is_path(str)


def _models_in(annotation):
    import typing

    from pydantic import BaseModel

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield annotation
    for a in typing.get_args(annotation):
        yield from _models_in(a)


def test_resolve_path():
    assert resolve_path("a/b.h5", "/x/y") == "/x/y/a/b.h5"
    assert resolve_path("/a/b.h5", "/x/y") == "/a/b.h5"
