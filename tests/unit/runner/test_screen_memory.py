"""Issue 20: the runner's memory grew with steps² (frozen-flow screens: 10 000 steps
> 4 GB, up to 10⁶ steps allowed). The screens' size is now checked against the memory
budget before any is generated (counted, not measured: no allocation happens)."""

from __future__ import annotations

import tracemalloc

import pytest

from morfeo_calib.errors import MorfeoError
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


def _cfg(mini_cfg, gib):
    return mini_cfg.model_copy(
        update={"compute": mini_cfg.compute.model_copy(update={"memory_limit_gib": gib})}
    )


def test_a_run_too_long_for_the_budget_is_refused_before_allocating(mini_cfg):
    rate = mini_cfg.loops.ho.rate_hz
    opts = RunnerOptions(duration_s=1_000_000 / rate, subharmonic_levels=0)  # 10⁶ steps
    tracemalloc.start()
    try:
        with pytest.raises(MorfeoError, match=r"phase screens .* GiB .*run fewer steps") as ei:
            PhysicalModel(_cfg(mini_cfg, 1.0), options=opts)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert ei.value.exit_code == 2 and "compute.memory_limit_gib" in str(ei.value)
    assert peak < 256 * 2**20  # nothing of the screens' size was allocated


def test_a_short_run_fits(mini_cfg):
    pm = PhysicalModel(
        _cfg(mini_cfg, 1.0), options=RunnerOptions(duration_s=0.05, subharmonic_levels=0)
    )
    assert pm.screens
