"""Shared fixtures for the product-store tests: a registered dummy type and a product factory."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.products import registry
from morfeo_calib.products.product import Dataset, Product
from tests.product_types import register_test_store, unregister_test_store


@pytest.fixture(autouse=True)
def test_store_type():
    """The loose ``test_store`` type the synthetic products of these tests are written as."""
    pt = register_test_store()
    yield pt
    unregister_test_store()


@pytest.fixture
def dummy_type():
    """Register ``test_dummy`` (requires dataset ``D`` and condition ``elevation_deg``)."""
    pt = registry.ProductType(
        "test_dummy",
        1,
        "Dummy type for the store tests.",
        required_datasets=("D",),
        required_conditions=("elevation_deg",),
    )
    registry.register(pt, replace=True)
    yield pt
    registry.unregister("test_dummy")


@pytest.fixture
def make_product():
    """Factory of small ``test_store`` products whose data depend on ``seed``."""

    def make(key="k0001", product="test_store", seed=0, conditions=None, **extra):
        rng = np.random.default_rng(seed)
        datasets = {
            "D": Dataset(rng.standard_normal((40, 30)), "rad/m", ("slope", "mode")),
            "blocks/LGSWFS1/M4/D": Dataset(
                rng.standard_normal((20, 10)).astype(np.float32), "rad/m", ("slope", "mode")
            ),
            "valid": Dataset(rng.random(16) > 0.5, "1", ("subaperture",)),
        }
        datasets.update(extra.pop("datasets", {}))
        fields = dict(
            product=product,
            key=key,
            datasets=datasets,
            config_sha256="c" * 64,
            config_slice={"wfs": [{"name": "LGSWFS1", "n_subap": 68}]},
            inputs={},
            conditions={"elevation_deg": 60.0} if conditions is None else conditions,
        )
        fields.update(extra)
        return Product(**fields)

    return make
