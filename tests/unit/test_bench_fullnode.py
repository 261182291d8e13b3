"""The full-node benchmark's parsers (the build's ``built in`` lines, ``time -v``)."""

from __future__ import annotations

import pytest

from bench.bench_fullnode import stage_seconds, time_v

BUILD = (
    "modal_bases [—]   ━━━━━━━━ built in 120.5 s  0:02:00\n"
    "degraded_command_matrix [elevation_deg=60, lgs_validity=[False, True]] ━━ built in 40.0 s\r"
    "degraded_command_matrix [elevation_deg=60, lgs_validity=[True, False]] ━━ built in 41.5 s\n"
    "build complete: 3 built, 0 up to date in /tmp/s\n"
)
TIME_V = (
    "\tElapsed (wall clock) time (h:mm:ss or m:ss): 1:02:03.50\n"
    "\tMaximum resident set size (kbytes): 16777216\n"
)


def test_stage_seconds_sums_products_per_stage():
    got = stage_seconds(BUILD)
    assert got["modal_bases"] == {"products": 1, "s": 120.5}
    assert got["degraded_command_matrix"]["products"] == 2
    assert got["degraded_command_matrix"]["s"] == pytest.approx(81.5)
    assert "build" not in got


def test_time_v_wall_and_peak():
    wall, peak = time_v(TIME_V)
    assert wall == pytest.approx(3723.5)
    assert peak == pytest.approx(16.0)
    assert time_v("") == (None, None)
