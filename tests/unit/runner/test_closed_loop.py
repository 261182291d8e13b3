"""The runner core as :class:`ClosedLoop`: stepping it frame by frame is :func:`run_loop`
(bit for bit), its metrics are available mid-run, and the loaded products are typed."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np
import pytest

from morfeo_calib.runner.lo_loop import LOProducts
from morfeo_calib.runner.loop import (
    ClosedLoop,
    ControllerSpec,
    Injections,
    LoopHooks,
    LoopOptions,
    LoopProducts,
    run_loop,
)
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.truth_loop import TruthProducts

STEPS = 40


def _zonal(pm: PhysicalModel) -> LoopProducts:
    """An integrator on M4: the pseudo-inverse of the runner's own LGS → M4 interaction."""
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )
    cols = pm.command_slices["M4"]
    r = np.linalg.pinv(pm.dm_to_slopes[rows][:, cols], rcond=1e-2)
    m2c = {
        d.name: np.eye(d.n_actuators) if d.name == "M4" else np.zeros((d.n_actuators, 0))
        for d in pm.dms
    }
    ho = ControllerSpec(
        num=np.array([0.4]), den=np.array([1.0, -1.0]), delay_frames=1.5,
        gain_ramp=np.linspace(0.2, 1.0, 5), rate_hz=pm.cfg.loops.ho.rate_hz,
    )  # fmt: skip
    return LoopProducts(mc=r, m2c=m2c, ho=ho, law="integrator", lo_tip_tilt=ho)


@pytest.fixture(scope="module")
def model(mini_cfg):
    rate = mini_cfg.loops.ho.rate_hz
    return PhysicalModel(
        mini_cfg, seed=2, options=RunnerOptions(duration_s=STEPS / rate, subharmonic_levels=0)
    )


def _same(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "modal_residual_psd":
            np.testing.assert_array_equal(x.psd, y.psd)
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y, f.name


def test_stepping_the_closed_loop_is_run_loop(model):
    products = _zonal(model)
    probe = lambda k: 1e-9 * np.cos(0.2 * k) * np.ones(model.n_commands)  # noqa: E731
    seen_a, seen_b = [], []
    model.reset_noise()
    a = run_loop(
        model, products, STEPS, science_every=3, probe=probe,
        on_frame=lambda k, c: seen_a.append(c.copy()),
    )  # fmt: skip
    model.reset_noise()
    loop = ClosedLoop(
        model, products, STEPS, LoopOptions(science_every=3), Injections(probe=probe),
        LoopHooks(on_frame=lambda k, c: seen_b.append(c.copy())),
    )  # fmt: skip
    for k in range(STEPS):
        assert loop.frames_run == k
        assert loop.step()
    b = loop.result()
    _same(a, b)
    np.testing.assert_array_equal(np.array(seen_a), np.array(seen_b))
    assert a.ngs["lo_loop"] == "runner_tip_tilt" and np.isfinite(a.wfe_nm).all()
    with pytest.raises(RuntimeError, match="planned for 40 frames"):
        loop.step()


def test_metrics_mid_run(model):
    model.reset_noise()
    loop = ClosedLoop(model, _zonal(model), STEPS, LoopOptions(settle_frames=10))
    for _ in range(25):
        loop.step()
    mid = loop.result()
    assert mid.frames_run == 25 and mid.time_s.size == len(range(10, 25, 2))
    assert mid.command_growth == np.inf  # its quarters are those of the planned run


def test_loaded_products_are_typed():
    for cls, name in (
        (LOProducts, "tip_tilt"),
        (LOProducts, "focus"),
        (TruthProducts, "controller"),
    ):
        assert typing.get_type_hints(cls)[name] is ControllerSpec
    hints = typing.get_type_hints(LoopProducts)
    assert all(h is not object for h in hints.values())
