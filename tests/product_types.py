"""A loose product type for the store tests (no dataset declared, nothing required).

The store tests write synthetic products (datasets ``D``, ``valid`` …) that are not the
layout of any pipeline product; the built-in types now declare their datasets and refuse
such products, so these tests use ``test_store`` (and ``test_store_b``) instead. Child
processes of the integration tests register the type themselves.
"""

from __future__ import annotations

from morfeo_calib.products import registry

TEST_STORE = registry.ProductType(
    "test_store", 1, "Loose product type of the store tests (datasets not declared)."
)

#: A second loose type, for the tests that need two types in one store.
TEST_STORE_B = registry.ProductType("test_store_b", 1, "Second loose type of the store tests.")


def register_test_store() -> registry.ProductType:
    registry.register(TEST_STORE_B, replace=True)
    return registry.register(TEST_STORE, replace=True)


def unregister_test_store() -> None:
    registry.unregister(TEST_STORE.name)
    registry.unregister(TEST_STORE_B.name)
