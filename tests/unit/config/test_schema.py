"""The committed JSON Schemas are the ones the models generate (run ``make schemas``)."""

from __future__ import annotations

from pathlib import Path

from morfeo_calib.config.schema import all_schemas, render

SCHEMAS = Path(__file__).resolve().parents[3] / "schemas"


def test_committed_schemas_match_the_models():
    for name, schema in all_schemas().items():
        path = SCHEMAS / name
        assert path.exists(), f"{path} missing: run `make schemas`"
        assert path.read_text(encoding="utf-8") == render(schema), (
            f"{path} is stale: run `make schemas` and commit the result"
        )
