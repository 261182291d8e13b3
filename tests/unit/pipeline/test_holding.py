"""What a build holds between stages: each product until its last reader, of it only the
datasets the remaining readers declare; what it does not hold is read, partially."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from morfeo_calib.pipeline.holding import HeldProducts, matching, subset, union
from morfeo_calib.products.product import Dataset, Product

NAMES = ["layer/A/L0/modal", "layer/B/L0/modal", "wfs/A/centroids", "wfs/B/centroids"]


def _product(key="k1", names=NAMES):
    ds = {n: Dataset(np.full(3, float(i)), "1", ("i",)) for i, n in enumerate(names)}
    return Product(product="test_inter", key=key, datasets=ds, config_sha256="0" * 64,
                   config_slice={}, inputs={}, conditions={})  # fmt: skip


class FakeStore:
    def __init__(self, product):
        self.product = product
        self.reads: list[list[str] | None] = []

    def entry(self, key):
        return SimpleNamespace(datasets={n: "sha" for n in self.product.datasets})

    def read(self, key, only=None):
        self.reads.append(None if only is None else sorted(only))
        names = sorted(self.product.datasets) if only is None else sorted(only)
        return subset(self.product, names)


def _item(key, **needs):
    """A plan item reading ``key`` as input ``inter`` with ``needs['inter']`` patterns."""
    pats = needs.get("inter")
    stage = SimpleNamespace(input_need=lambda name: None if pats is None else frozenset(pats))
    return SimpleNamespace(input_keys={"inter": key}, stage=stage)


def _writer():
    return SimpleNamespace(input_keys={}, stage=SimpleNamespace(input_need=lambda n: None))


def test_matching_and_union():
    assert matching(NAMES, None) == NAMES
    assert matching(NAMES, frozenset({"wfs/*/centroids"})) == NAMES[2:]
    assert union([frozenset({"a"}), frozenset({"b"})]) == frozenset({"a", "b"})
    assert union([frozenset({"a"}), None]) is None


def test_subset_shares_the_arrays_and_keeps_the_provenance():
    p = _product()
    s = subset(p, NAMES[2:])
    assert sorted(s.datasets) == NAMES[2:] and s.key == p.key
    assert s.datasets[NAMES[2]].data is p.datasets[NAMES[2]].data
    assert subset(p, NAMES) is p


def test_a_product_is_held_shrunk_to_its_remaining_readers_then_dropped():
    p = _product()
    items = [_writer(), _item("k1"), _item("k1", inter=["wfs/*/centroids"])]
    held = HeldProducts(items, FakeStore(p))
    held.keep(p, 0)  # a whole reader follows: held whole
    assert held.held_datasets("k1") == NAMES
    assert sorted(held.get("k1", 1, None).datasets) == NAMES
    assert held.after(1)  # only the centroids reader is left
    assert held.held_datasets("k1") == NAMES[2:]
    got = held.get("k1", 2, frozenset({"wfs/*/centroids"}))
    assert sorted(got.datasets) == NAMES[2:]
    assert held.after(2) and "k1" not in held


def test_what_is_not_held_is_read_with_what_later_readers_need():
    p = _product()
    store = FakeStore(p)
    items = [_item("k1", inter=["wfs/A/*"]), _item("k1", inter=["wfs/B/*"])]
    held = HeldProducts(items, store)
    first = held.get("k1", 0, frozenset({"wfs/A/*"}))
    assert sorted(first.datasets) == ["wfs/A/centroids"]  # the stage sees what it declares
    assert store.reads == [["wfs/A/centroids", "wfs/B/centroids"]]  # one read for both
    held.after(0)
    assert held.held_datasets("k1") == ["wfs/B/centroids"]
    assert sorted(held.get("k1", 1, frozenset({"wfs/B/*"})).datasets) == ["wfs/B/centroids"]
    assert len(store.reads) == 1


def test_a_forgotten_product_is_read_again_by_its_next_reader():
    p = _product()
    store = FakeStore(p)
    items = [_writer(), _item("k1"), _item("k1")]
    held = HeldProducts(items, store)
    held.keep(p, 0)
    held.get("k1", 1, None)
    held.forget("k1")
    assert "k1" not in held
    assert sorted(held.get("k1", 2, None).datasets) == NAMES and store.reads == [None]


def test_an_undeclared_dataset_is_not_visible_to_the_stage():
    p = _product()
    items = [_writer(), _item("k1", inter=["wfs/*/centroids"])]
    held = HeldProducts(items, FakeStore(p))
    held.keep(p, 0)
    got = held.get("k1", 1, frozenset({"wfs/*/centroids"}))
    with pytest.raises(KeyError):
        got.datasets["layer/A/L0/modal"]


def test_a_stage_declares_datasets_of_its_inputs_only():
    from morfeo_calib.pipeline.stage import Stage

    with pytest.raises(ValueError, match="input_datasets names non-inputs"):
        Stage("s", "t", lambda ctx: None, reads=("name",), inputs=("a",),
              input_datasets={"b": ("x",)})  # fmt: skip
    st = Stage("s", "t", lambda ctx: None, reads=("name",), inputs=("a", "b"),
               input_datasets={"a": ("x/*",)})  # fmt: skip
    assert st.input_need("a") == frozenset({"x/*"}) and st.input_need("b") is None
