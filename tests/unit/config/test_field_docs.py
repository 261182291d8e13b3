"""Every configuration field is described, in the JSON Schema and with its unit."""

from __future__ import annotations

import pytest

from morfeo_calib.config.field_docs import (
    FIELD_DOCS,
    config_models,
    description,
    missing_descriptions,
)
from morfeo_calib.config.schema import config_schema

#: field-name suffix → the unit its description must state
UNIT_OF_SUFFIX = {
    "_m": "[m",
    "_deg": "[deg",
    "_arcsec": "[arcsec",
    "_nm": "[nm",
    "_hz": "[Hz",
    "_s": "[s",
    "_gib": "[GiB",
    "_pitch": "pitch",
    "_subap": "subapertures",
}


def test_every_field_has_a_description_and_none_is_stale():
    assert missing_descriptions() == []


def test_every_schema_property_carries_its_description():
    schema = config_schema()
    nodes = [("SystemConfig", schema)] + list(schema["$defs"].items())
    models = config_models()
    seen = 0
    for name, node in nodes:
        if name not in models:
            continue
        for field_name, prop in node.get("properties", {}).items():
            assert prop.get("description"), f"{name}.{field_name} has no description"
            assert prop["description"] == description(name, field_name)
            seen += 1
    assert seen == sum(len(c.model_fields) for c in models.values())


@pytest.mark.parametrize("key", sorted(FIELD_DOCS))
def test_a_description_states_the_unit_of_its_field_name(key):
    field_name = key.split(".", 1)[1]
    for suffix, unit in UNIT_OF_SUFFIX.items():
        # the longest matching suffix decides (``_per_s`` fields state their own unit)
        if field_name.endswith(suffix) and "_per_" not in field_name and "_m_s" not in field_name:
            text = FIELD_DOCS[key].lower()
            assert unit.lower() in text, f"{key}: description must state {unit!r}"
            break


def test_a_subclass_inherits_the_description_of_its_base_field():
    # HOLoop's rate is Loop's: one text, found through the bases
    assert description("HOLoop", "rate_hz") == FIELD_DOCS["Loop.rate_hz"]
