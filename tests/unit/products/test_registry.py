"""Product-type registry and the products schema."""

from __future__ import annotations

import json

import pytest

from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products import registry

PIPELINE_TYPES = {
    "interaction",
    "misregistration",
    "reconstructor",
    "projection",
    "ttf_filter",
    "command_matrix",
    "polc",
    "lo_reconstructor",
    "ref_reconstructor",
    "temporal_filters",
    "multirate_lut",
    "ncpa_lut",
    "validation_report",
}


def test_pipeline_types_are_registered_at_version_1():
    assert PIPELINE_TYPES <= set(registry.names())
    for name in PIPELINE_TYPES:
        pt = registry.get(name)
        assert pt.schema_version == 1
        assert pt.description
    assert "dm/*/*/modal" in registry.get("interaction").required_datasets
    assert registry.get("interaction").required_conditions == ("elevation_deg",)


def test_every_builtin_type_describes_its_datasets():
    """Each type a writer exists for declares its datasets with units and dims; only the
    reserved names (no writer yet) declare none."""
    builtin = {pt.name: pt for pt in registry.builtin_types()}
    assert set(builtin) <= set(registry.names())
    for name, pt in builtin.items():
        if name in registry.RESERVED:
            assert pt.datasets == (), name
            continue
        assert pt.datasets, f"{name} declares no dataset"
        # an open type (misregistration: an estimate may hold no pair) may require none
        assert pt.required_datasets or not pt.closed, f"{name} requires no dataset"
        for spec in pt.datasets:
            assert spec.allowed_units and all(spec.allowed_units), (name, spec.pattern)
            assert spec.dims is None or all(spec.dims) or spec.dims == (), (name, spec.pattern)
        assert registry.get(name) == pt


def test_declared_datasets_are_checked_names_units_and_dims():
    spec = registry.DatasetSpec
    pt = registry.ProductType(
        "test_declared",
        1,
        "",
        datasets=(
            spec("R", ("1/rad", "m/rad"), ("mode", "slope")),
            spec("blocks/*/D", "rad/m", ("slope", "mode"), required=False),
        ),
    )
    assert pt.required_datasets == ("R",)

    class D:
        def __init__(self, units, dims):
            self.units, self.dims = units, dims

    ok = {"R": D("m/rad", ("mode", "slope")), "blocks/W/M4/D": D("rad/m", ("slope", "mode"))}
    assert pt.problems(ok, {}) == []
    assert pt.problems(list(ok), {}) == []  # names only: no units/dims to check
    bad = {"R": D("m", ("slope", "mode")), "extra": D("1", ())}
    assert pt.problems(bad, {}) == [
        "dataset 'R' has units 'm', declared '1/rad' or 'm/rad'",
        "dataset 'R' has dims ['slope', 'mode'], declared ['mode', 'slope']",
        "dataset 'extra' is not declared by product type 'test_declared' "
        "(declare it in the type's DatasetSpec list)",
    ]
    open_ = registry.ProductType("test_open", 1, "", datasets=pt.datasets, closed=False)
    assert open_.problems({"R": D("m/rad", ("mode", "slope")), "extra": D("1", ())}, {}) == []
    doc = pt.to_json()
    assert doc["datasets"][0] == {
        "pattern": "R",
        "units": ["1/rad", "m/rad"],
        "dims": ["mode", "slope"],
        "description": "",
        "required": True,
    }


def test_unknown_type_is_an_integrity_error_listing_known_types():
    with pytest.raises(ProductIntegrityError, match="unknown product type 'nope'") as ei:
        registry.get("nope")
    assert "command_matrix" in str(ei.value)
    assert ei.value.exit_code == 3


def test_register_is_idempotent_and_refuses_conflicts(dummy_type):
    registry.register(dummy_type)  # identical definition: no-op
    other = registry.ProductType("test_dummy", 2, "changed")
    with pytest.raises(ValueError, match="already registered with a different definition"):
        registry.register(other)
    registry.register(other, replace=True)
    assert registry.get("test_dummy").schema_version == 2


def test_product_type_validation():
    with pytest.raises(ValueError, match=">= 1"):
        registry.ProductType("x", 0, "")
    with pytest.raises(TypeError, match="must be an int"):
        registry.ProductType("x", 1.0, "")
    with pytest.raises(ValueError, match="invalid product type name"):
        registry.register(registry.ProductType("Bad-Name", 1, ""))


def test_required_dataset_patterns_and_conditions():
    pt = registry.ProductType(
        "test_patterns",
        1,
        "",
        required_datasets=("Mc", "blocks/*/D"),
        required_conditions=("elevation_deg",),
    )
    assert pt.problems(["Mc", "blocks/LGSWFS1/M4/D"], {"elevation_deg": 30.0}) == []
    assert pt.problems(["Mc"], {}) == [
        "missing required dataset 'blocks/*/D'",
        "missing required condition 'elevation_deg'",
    ]
    assert pt.problems(["mc", "blocks/X/d"], {"elevation_deg": 1}) == [
        "missing required dataset 'Mc'",
        "missing required dataset 'blocks/*/D'",
    ]


def test_products_schema_describes_every_registered_type(dummy_type):
    doc = registry.products_schema()
    json.dumps(doc, allow_nan=False)
    assert set(doc["products"]) == set(registry.names())
    assert doc["products"]["test_dummy"] == {
        "schema_version": 1,
        "description": "Dummy type for the store tests.",
        "required_datasets": ["D"],
        "required_conditions": ["elevation_deg"],
    }
    for attr in ("product", "schema_version", "key", "created_utc", "git_sha", "conditions"):
        assert attr in doc["root_attributes"]
    assert set(doc["dataset_attributes"]) == {"units", "dims", "dtype", "sha256"}


def test_config_schema_module_publishes_products_json():
    from morfeo_calib.config.schema import all_schemas

    schemas = all_schemas()
    assert schemas["products.json"]["products"]["command_matrix"]["schema_version"] == 1
