"""The per-stage memory benchmark's table and its peak counter reset."""

from __future__ import annotations

import numpy as np
import pytest

from bench.bench_stage_memory import _reset_peak, _status_gib, stage_table


def test_stage_table_sums_seconds_and_keeps_the_largest_figures():
    rows = [
        {"stage": "a", "s": 1.0, "rss_start_gib": 1.0, "peak_gib": 3.0, "plan_gib": 1.5},
        {"stage": "b", "s": 2.0, "rss_start_gib": 2.0, "peak_gib": 2.5, "plan_gib": 0.4},
        {"stage": "b", "s": 3.0, "rss_start_gib": 1.5, "peak_gib": 2.4, "plan_gib": 0.5},
    ]
    got = stage_table(rows)
    assert got["a"] == {"products": 1, "s": 1.0, "rss_start_gib": 1.0, "peak_gib": 3.0,
                        "plan_gib": 1.5, "increment_gib": 2.0}  # fmt: skip
    assert got["b"]["products"] == 2 and got["b"]["s"] == 5.0
    assert got["b"]["peak_gib"] == 2.5 and got["b"]["plan_gib"] == 0.5
    assert got["b"]["increment_gib"] == pytest.approx(0.9)  # 2.4 - 1.5, not 2.5 - 2.0


def test_the_peak_counter_is_reset_to_the_current_resident_memory():
    big = np.ones(64 * 2**20 // 8)  # 64 MiB touched
    high = _status_gib("VmHWM:")
    del big
    _reset_peak()
    assert _status_gib("VmHWM:") < high - 0.03
