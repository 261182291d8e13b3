"""The Ref loop's accelerated step response in closed loop (runner/ref_step.py): the
correct mini products remove an LGS-path astigmatism at a loop gain within a factor two
of the configured one; a sign-flipped Ref reconstructor makes it grow, one ten times too
weak barely moves it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from morfeo_calib.runner.gate import config_plant
from morfeo_calib.runner.ngs_sensors import cycle_period
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.ref_step import CYCLES, ref_step_checks


def _model(cfg):
    cycle = cycle_period(cfg.loops.ref.rate_hz, cfg.loops.ho.rate_hz)
    return PhysicalModel(
        cfg, seed=0, options=RunnerOptions(duration_s=(CYCLES * cycle + 5) / cfg.loops.ho.rate_hz)
    )


def _scaled(products, k: float):
    tr = products.truth
    return dataclasses.replace(
        products, truth=dataclasses.replace(tr, matrices={p: k * m for p, m in tr.matrices.items()})
    )


@pytest.mark.parametrize("scale, passes", [(1.0, True), (-1.0, False), (0.1, False)])
def test_ref_step_gain(mini_cfg, ngs_loop_products, scale, passes):
    products = _scaled(config_plant(mini_cfg, ngs_loop_products), scale)
    (check,), fig = ref_step_checks(mini_cfg, _model(mini_cfg), products)
    assert check.name == "ref_step_gain_error" and check.passed is passes, fig
    assert not fig["diverged"]
    # the HO loop alone puts the LGS-path aberration on the science path
    assert fig["science_z5_ho_only_nm"] == pytest.approx(-50.0, rel=0.15)
    q = np.asarray(fig["remaining"])
    if scale > 0 and passes:
        assert q[-1] < 0.35 and 0.5 < fig["gain_ratio"] < 2.0
    if scale < 0:
        assert q[-1] > 1.5  # the wrong sign adds to the error


def test_the_response_to_the_disturbance_does_not_depend_on_the_screens(
    mini_cfg, ngs_loop_products
):
    """The premise of the check's frozen screens: the loops are linear, so the commands'
    response to the LGS-path bias (biased minus unbiased run, same noise draws) is the
    same whether the screens evolve or stay frozen at t = 0."""
    from morfeo_calib.runner.loop import run_loop
    from morfeo_calib.runner.ref_step import accelerated, lgs_bias

    products = accelerated(config_plant(mini_cfg, ngs_loop_products), mini_cfg)
    pm = _model(mini_cfg)
    bias = lgs_bias(pm)
    response = {}
    for frozen in (False, True):
        final = []
        for b in (bias, None):
            pm.reset_noise()
            r = run_loop(pm, products, 60, settle_frames=30, frozen=frozen, lgs_slope_bias=b)
            final.append(r.final_commands)
        response[frozen] = final[0] - final[1]
    scale = np.max(np.abs(response[False]))
    assert scale > 0
    np.testing.assert_allclose(response[True], response[False], rtol=0, atol=1e-9 * scale)
