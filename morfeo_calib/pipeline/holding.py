"""What a build keeps in memory between its stages.

A node's inputs are several GiB each at full scale (the layer interaction 5 GiB, ``R``
5 GiB, ``B̂`` 3 GiB), so the build holds a product only until its last reader, and of it
only the datasets its remaining readers declare (:attr:`Stage.input_datasets`: dataset
name patterns per input, ``fnmatch`` style; an input without a declaration is read whole).
A product the build does not hold is read from the store — only the declared datasets,
checksums verified — when a stage needs it. A stage that has copied what it needs from
an input releases it (:meth:`StageContext.release`); the build then forgets it.

A *need* is a frozenset of dataset patterns, or ``None`` for the whole product.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from fnmatch import fnmatchcase
from typing import TYPE_CHECKING

from morfeo_calib.products.product import Product

if TYPE_CHECKING:
    from morfeo_calib.pipeline.build import PlanItem
    from morfeo_calib.products.store import Store

Need = frozenset[str] | None


def matching(names: Iterable[str], need: Need) -> list[str]:
    """The dataset names of ``names`` that ``need`` asks for (all when ``None``)."""
    if need is None:
        return list(names)
    return [n for n in names if any(fnmatchcase(n, p) for p in need)]


def union(needs: Iterable[Need]) -> Need:
    """One need covering all of ``needs`` (``None`` when any of them is the whole)."""
    out: set[str] = set()
    for n in needs:
        if n is None:
            return None
        out |= n
    return frozenset(out)


def subset(product: Product, names: Sequence[str]) -> Product:
    """``product`` with only the datasets ``names`` (the same arrays, not copies)."""
    if len(names) == len(product.datasets):
        return product
    return dataclasses.replace(product, datasets={n: product.datasets[n] for n in names})


def return_freed_memory() -> None:
    """Give the memory of freed arrays back to the operating system (glibc
    ``malloc_trim``; elsewhere nothing). Arrays below glibc's mmap threshold (up to 32 MiB)
    live in its heap, and freeing them leaves the pages resident for its own reuse — not
    for the large arrays a following stage maps — so a released input would still count
    in the node's peak memory."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


class HeldProducts:
    """The products a build holds for its later readers (module docstring).

    ``items`` is the plan in build order; reader ``i`` of product ``k`` is an item whose
    ``input_keys`` name ``k``. :meth:`get` gives item ``i`` its input, :meth:`keep` offers a
    product just written, :meth:`after` drops what no later item needs.
    """

    def __init__(self, items: Sequence[PlanItem], store: Store):
        self._store = store
        self._readers: dict[str, list[tuple[int, Need]]] = {}
        for i, it in enumerate(items):
            for name, key in it.input_keys.items():
                self._readers.setdefault(key, []).append((i, it.stage.input_need(name)))
        self._held: dict[str, Product] = {}
        self._names: dict[str, list[str]] = {}  # every dataset name of a held product

    def __contains__(self, key: str) -> bool:
        return key in self._held

    def held_datasets(self, key: str) -> list[str]:
        """The dataset names of ``key`` held now (empty when it is not held)."""
        return sorted(self._held[key].datasets) if key in self._held else []

    def later_need(self, key: str, index: int) -> tuple[bool, Need]:
        """(whether an item after ``index`` reads ``key``, what they need together)."""
        needs = [n for i, n in self._readers.get(key, []) if i > index]
        return bool(needs), union(needs)

    def get(self, key: str, index: int, need: Need) -> Product:
        """Input ``key`` of item ``index`` with the datasets ``need`` asks for; held or
        read from the store (with what later readers need too, which is then held)."""
        if key not in self._names:
            self._names[key] = sorted(self._store.entry(key).datasets)
        wanted = matching(self._names[key], need)
        held = self._held.get(key)
        if held is None or not set(wanted) <= set(held.datasets):
            _, later = self.later_need(key, index)
            want = union([need, later])
            only = None if want is None else matching(self._names[key], want)
            held = self._store.read(key, only=only)
            self._held[key] = held
        return subset(held, wanted)

    def keep(self, product: Product, index: int) -> None:
        """Hold ``product`` (written by item ``index``) for its later readers, if any."""
        later, need = self.later_need(product.key, index)
        if later:
            self._names[product.key] = sorted(product.datasets)
            self._held[product.key] = subset(product, matching(sorted(product.datasets), need))

    def forget(self, key: str) -> None:
        self._held.pop(key, None)

    def after(self, index: int) -> bool:
        """Drop every held product (or dataset) no item after ``index`` reads; whether
        anything was dropped."""
        dropped = False
        for key in list(self._held):
            later, need = self.later_need(key, index)
            if not later:
                del self._held[key]
                dropped = True
                continue
            held = self._held[key]
            names = matching(sorted(held.datasets), need)
            if len(names) < len(held.datasets):
                self._held[key] = subset(held, names)
                dropped = True
        return dropped
