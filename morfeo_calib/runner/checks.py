"""One named verdict of the validation gate: value, threshold, comparison, pass/fail.

Every check of the gate (:mod:`morfeo_calib.runner.gate`: the algebraic checks of
:mod:`morfeo_calib.runner.algebraic_checks` before the loop, the closed-loop checks after
it) is a :class:`GateCheck`; its *margin* says how far the value sits from the threshold
(positive: inside, in the check's own unit and as a fraction of the threshold).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class GateCheck:
    """One check: its value, the threshold, the comparison (``<=`` or ``>=``), verdict."""

    name: str
    value: float
    threshold: float
    comparison: str
    passed: bool
    unit: str = "1"
    #: store keys of the products whose data this check read (the gate's coverage report:
    #: :class:`~morfeo_calib.products.registry.GateCoverage`)
    products: tuple[str, ...] = ()

    @property
    def margin(self) -> float:
        """``threshold − value`` for ``<=``, ``value − threshold`` for ``>=`` (> 0: inside;
        ``-inf`` for a non-finite value)."""
        if not math.isfinite(self.value):
            return -math.inf
        return (
            self.threshold - self.value if self.comparison == "<=" else self.value - self.threshold
        )

    @property
    def relative_margin(self) -> float:
        """:attr:`margin` over ``|threshold|`` (``margin`` itself for a zero threshold)."""
        t = abs(self.threshold)
        return self.margin / t if t > 0 else self.margin

    def describe(self) -> str:
        verdict = "pass" if self.passed else "FAIL"
        return (
            f"{verdict}: {self.name} = {fmt(self.value)} {self.unit} "
            f"(must be {self.comparison} {fmt(self.threshold)})"
        )


def fmt(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else str(x)


def check(
    name: str,
    value: float,
    threshold: float,
    comparison: str,
    unit: str = "1",
    products: Iterable[str | None] = (),
):
    """A :class:`GateCheck`; a NaN value fails, ±inf compares as a number. ``products``:
    the store keys of the products the check read (``None`` entries are dropped)."""
    v = float(value)
    if math.isnan(v):
        ok = False
    elif comparison == "<=":
        ok = v <= threshold
    elif comparison == ">=":
        ok = v >= threshold
    else:
        raise ValueError(f"unknown comparison {comparison!r}")
    keys = tuple(dict.fromkeys(k for k in products if k))
    return GateCheck(name, v, float(threshold), comparison, bool(ok), unit, keys)
