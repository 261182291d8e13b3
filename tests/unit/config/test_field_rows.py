"""``config show --fields``: every leaf field with its value, default, set-ness, text."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from cli.app import app
from morfeo_calib.config import load_config
from morfeo_calib.config.field_docs import field_rows
from tests.conftest import MINI, mutated_yaml


def test_rows_say_which_values_the_file_sets_and_what_the_default_is(tmp_path):
    def mutate(d):
        d["telescope"].pop("science_fov_arcsec", None)
        d["telescope"]["spider_angle_deg"] = 12.5

    p = tmp_path / "c.yaml"
    p.write_text(mutated_yaml(MINI, mutate))
    rows = {r["path"]: r for r in field_rows(load_config(p))}
    fov = rows["telescope.science_fov_arcsec"]
    assert (fov["set"], fov["value"], fov["default"]) == (False, 60.0, 60.0)
    spider = rows["telescope.spider_angle_deg"]
    assert (spider["set"], spider["value"], spider["default"]) == (True, 12.5, 0.0)
    assert rows["name"]["required"] and rows["name"]["default"] is None
    # sequences of models are expanded per element, every row described
    cfg = load_config(p)
    for i, w in enumerate(cfg.wfs):
        assert rows[f"wfs[{i}].n_subap"]["value"] == w.n_subap
    assert all(r["description"] for r in rows.values())


def test_config_show_fields_json_lists_every_leaf(tmp_path):
    res = CliRunner().invoke(app, ["config", "show", str(MINI), "--fields", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    paths = [r["path"] for r in doc["fields"]]
    assert len(paths) == len(set(paths))
    assert "loops.ho.controller" not in paths  # a model: expanded into its leaves
    assert "loops.ho.controller.gain" in paths
    assert doc["config"]["name"] == "mini"
