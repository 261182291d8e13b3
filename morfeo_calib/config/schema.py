"""JSON Schemas generated from the pydantic models (``schemas/*.json``)."""

from __future__ import annotations

import json
from pathlib import Path

from morfeo_calib.config.field_docs import annotate_schema
from morfeo_calib.config.models import SystemConfig


def config_schema() -> dict:
    """JSON Schema of a system configuration file, every property described
    (:mod:`morfeo_calib.config.field_docs`)."""
    schema = annotate_schema(SystemConfig.model_json_schema(mode="validation"))
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "morfeo_calib/config.schema.json"
    return schema


def all_schemas() -> dict[str, dict]:
    """Every schema the project publishes, by file name."""
    out = {"config.schema.json": config_schema()}
    try:  # the product registry lands with the product store
        from morfeo_calib.products.registry import products_schema
    except ImportError:  # pragma: no cover - transitional
        pass
    else:
        out["products.json"] = products_schema()
    return out


def render(schema: dict) -> str:
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def write_schemas(directory: str | Path) -> list[Path]:
    """Write every schema into ``directory``; returns the paths written."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, schema in all_schemas().items():
        p = d / name
        p.write_text(render(schema), encoding="utf-8")
        paths.append(p)
    return paths
