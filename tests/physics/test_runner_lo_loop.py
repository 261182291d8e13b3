"""The runner's LO loop from the products (runner/lo_loop.py): multirate LO WFS frames,
the look-up table's reconstructor per validity pattern, the complementary tip-tilt
filter, on the mini products with the HO loop closed."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.runner.loop import LinearController, run_loop
from morfeo_calib.runner.masked_controller import MaskedController
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

STEPS = 400


def _run(cfg, products, inhibit=(), seed=0, **kw):
    pm = PhysicalModel(cfg, seed=seed, options=RunnerOptions(duration_s=STEPS / 500.0))
    for name in inhibit:
        pm.inhibit(name)
    return run_loop(pm, products, STEPS, truth_loop=False, **kw)


def _tt_ratio(r) -> float:
    """Field RMS of the closed-loop science tip-tilt over the open-loop one."""
    return r.field_mean(r.tip_tilt_nm) / r.field_mean(r.open_loop_tip_tilt_nm)


def test_masked_controller_is_the_difference_equation_and_holds():
    rng = np.random.default_rng(1)
    num, den, ramp = np.array([0.4, -0.52, 0.153]), np.array([1.0, -1.995, 0.995]), [0, 0.5, 1]
    a, b = MaskedController(num, den, 3, ramp), LinearController(num, den, 3, ramp)
    for _ in range(30):
        e = rng.normal(size=3)
        np.testing.assert_allclose(a.step(e), b.step(e), rtol=1e-12, atol=1e-15)
    before = a.command.copy()
    after = a.step(rng.normal(size=3), np.array([True, False, True]))
    assert after[1] == before[1] and after[0] != before[0]


def test_lo_loop_of_the_products_corrects_the_field_tip_tilt(mini_cfg, ngs_loop_products):
    assert ngs_loop_products.lo is not None
    r = _run(mini_cfg, ngs_loop_products)
    assert r.ngs["lo_loop"] == "products"
    # LOWFS3 (250 Hz) delivers every second HO frame: both LUT patterns, alternately.
    assert r.ngs["lo_patterns"] == {"110": STEPS // 2, "111": STEPS // 2}
    assert not r.diverged and r.command_growth < 2.0 and r.residual_growth < 2.0
    # Measured, seed 0: 0.40 (the legacy runner tip-tilt loop: 0.52; no LO loop: 1.00).
    assert _tt_ratio(r) < 0.5
    off = _run(mini_cfg, ngs_loop_products, ngs_tip_tilt=False)
    assert _tt_ratio(off) > 0.9


@pytest.mark.parametrize(("lost", "patterns"), [("LOWFS3", {"110"}), ("LOWFS1", {"010", "011"})])
def test_a_lost_ngs_uses_the_remaining_sensors_pattern(mini_cfg, ngs_loop_products, lost, patterns):
    r = _run(mini_cfg, ngs_loop_products, inhibit=(lost,))
    assert set(r.ngs["lo_patterns"]) == patterns
    assert not r.diverged and r.command_growth < 2.0 and r.residual_growth < 2.0
    # Measured, seed 0: 0.60 (LOWFS3 lost), 0.58 (LOWFS1 lost); all three: 0.40.
    assert _tt_ratio(r) < 0.7, _tt_ratio(r)
