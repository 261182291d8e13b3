"""Versioned HDF5 product store: write, read, verify, catalog.

* :mod:`~morfeo_calib.products.product` — :class:`Product` and :class:`Dataset`;
* :mod:`~morfeo_calib.products.registry` — product types and their schema versions;
* :mod:`~morfeo_calib.products.hdf5io` — one product ↔ one HDF5 file, atomic and checked;
* :mod:`~morfeo_calib.products.store` — the store directory, its catalog and lookup.
"""

from morfeo_calib.products.hdf5io import (
    VerifyProblem,
    dataset_checksums,
    read_product,
    verify_file,
    write_product,
)
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import ProductType, get, products_schema, register
from morfeo_calib.products.store import CatalogEntry, DatasetDiff, Store, diff

__all__ = [
    "CatalogEntry",
    "Dataset",
    "DatasetDiff",
    "Product",
    "ProductType",
    "Store",
    "VerifyProblem",
    "dataset_checksums",
    "diff",
    "get",
    "products_schema",
    "read_product",
    "register",
    "verify_file",
    "write_product",
]
