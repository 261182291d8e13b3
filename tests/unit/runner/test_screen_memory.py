"""Issue 20: the runner's memory grew with the run length (frozen-flow screens sized by
the wind travel: 10 000 steps > 4 GB). The screens are now fixed buffers extruded by the
wind and the loop's metrics running accumulators: memory independent of the step count.
Measured with tracemalloc (allocations, not time)."""

from __future__ import annotations

import tracemalloc

import numpy as np

from morfeo_calib.runner.loop import ControllerSpec, LoopProducts, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


def _cfg(mini_cfg, gib):
    return mini_cfg.model_copy(
        update={"compute": mini_cfg.compute.model_copy(update={"memory_limit_gib": gib})}
    )


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_million_steps_fit_the_screens_of_a_short_run(mini_cfg):
    rate = mini_cfg.loops.ho.rate_hz
    cfg = _cfg(mini_cfg, 1.0)
    models = {}

    def build(steps):
        opts = RunnerOptions(duration_s=steps / rate, subharmonic_levels=0)
        models[steps] = PhysicalModel(cfg, options=opts)

    short, long = _peak(lambda: build(100)), _peak(lambda: build(1_000_000))
    assert abs(long - short) < 2**20, (short, long)
    a, b = models[100].screens, models[1_000_000].screens
    assert [s.opd.shape for s in a] == [s.opd.shape for s in b]
    for s in b:  # the buffer: the window's larger side + a margin, whatever the run
        assert s.opd.shape[0] <= 1.1 * max(s.grid.shape) + 8


def _open_loop_products(pm: PhysicalModel) -> LoopProducts:
    """No correction (Mc = 0): the loop still reads the screens, the WFSs, the science."""
    n_lgs = sum(
        pm.slope_slices[s.name].stop - pm.slope_slices[s.name].start
        for s in pm.wfs
        if s.kind == "lgs"
    )
    m2c = {d.name: np.eye(d.n_actuators)[:, :4] for d in pm.dms}
    ho = ControllerSpec(
        num=np.array([0.3]),
        den=np.array([1.0, -1.0]),
        delay_frames=1.0,
        gain_ramp=np.array([]),
        rate_hz=pm.cfg.loops.ho.rate_hz,
    )
    return LoopProducts(mc=np.zeros((4 * len(pm.dms), n_lgs)), m2c=m2c, ho=ho)


def test_loop_memory_does_not_grow_with_the_steps(mini_cfg):
    rate = mini_cfg.loops.ho.rate_hz
    n = 60
    pm = PhysicalModel(
        mini_cfg, options=RunnerOptions(duration_s=10 * n / rate, subharmonic_levels=0)
    )
    products = _open_loop_products(pm)

    def run(steps):
        r = run_loop(pm, products, steps, ngs_tip_tilt=False, truth_loop=False)
        assert r.frames_run == steps and not r.diverged

    run(n)  # warm: the extrusion operators are built (and cached) once
    short = _peak(lambda: run(n))
    long = _peak(lambda: run(10 * n))
    # The 10 × longer run extrudes every screen past its buffer (20 m/s: 480 px).
    assert max(s._done[0] + s._done[1] for s in pm.screens) > max(s.n for s in pm.screens)
    assert long - short < 2**20, (short, long)
