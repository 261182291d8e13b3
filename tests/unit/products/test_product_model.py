"""Dataset and Product validation."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.products.product import Dataset, Product, canonical_dtype


def _product(**kw):
    fields = dict(
        product="interaction",
        key="k1",
        datasets={},
        config_sha256="0" * 64,
        config_slice={},
        inputs={},
        conditions={},
    )
    fields.update(kw)
    return Product(**fields)


def test_dataset_dims_must_match_ndim():
    Dataset(np.zeros((2, 3)), "m", ("a", "b"))
    Dataset(np.float64(1.0), "m", ())
    with pytest.raises(ValueError, match="name 1 axes but the array has 2"):
        Dataset(np.zeros((2, 3)), "m", ("a",))
    with pytest.raises(TypeError, match="non-empty strings"):
        Dataset(np.zeros(2), "m", ("",))


def test_dataset_rejects_unsupported_dtypes():
    with pytest.raises(TypeError, match="unsupported dtype"):
        Dataset(np.array(["a", "b"]), "1", ("n",))
    with pytest.raises(TypeError, match="unsupported dtype"):
        Dataset(np.array([object(), 1], dtype=object), "1", ("n",))


def test_canonical_dtype_is_little_endian():
    assert canonical_dtype(np.dtype(">f8")) == np.dtype("<f8")
    assert canonical_dtype(np.dtype(">c8")).str == "<c8"
    assert canonical_dtype(np.dtype(bool)).str == "|b1"


@pytest.mark.parametrize("key", ["", "a/b", "../x", ".hidden", "a b", "k" * 201])
def test_product_rejects_bad_keys(key):
    with pytest.raises(ValueError, match="invalid product key"):
        _product(key=key)


@pytest.mark.parametrize("name", ["", "a//b", "/a", "a/", "a/../b", "a/./b", "a b", ".x"])
def test_product_rejects_bad_dataset_names(name):
    with pytest.raises(ValueError, match="dataset name"):
        _product(datasets={name: Dataset(np.zeros(1), "1", ("n",))})


def test_dataset_cannot_also_be_a_group():
    ds = Dataset(np.zeros(1), "1", ("n",))
    with pytest.raises(ValueError, match="'blocks/W1' cannot also be a group"):
        _product(datasets={"blocks/W1": ds, "blocks/W1/M4/D": ds, "blocks-x": ds})
    _product(datasets={"blocks/W1/D": ds, "blocks/W1-x": ds, "blocks.x": ds})


def test_product_type_name_is_checked():
    with pytest.raises(ValueError, match="invalid product type name"):
        _product(product="Command Matrix")


def test_json_fields_are_normalised():
    p = _product(
        conditions={"elevation_deg": np.float64(57.3), "validity": (True, False)},
        metadata={"n": np.int64(3)},
    )
    assert p.conditions == {"elevation_deg": 57.3, "validity": [True, False]}
    assert type(p.conditions["elevation_deg"]) is float
    assert type(p.metadata["n"]) is int


def test_json_fields_must_be_finite_and_serialisable():
    with pytest.raises(ValueError, match="conditions is not JSON-serialisable"):
        _product(conditions={"elevation_deg": float("nan")})
    with pytest.raises(ValueError, match="metadata is not JSON-serialisable"):
        _product(metadata={"x": object()})
    with pytest.raises(TypeError, match="inputs\\['im'\\] must be a product key"):
        _product(inputs={"im": 3})
