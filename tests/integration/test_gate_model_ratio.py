"""Issue 18: the gate's model check rejects a 10 % degradation at every elevation.

``reference_model_residual_ratio`` compares the products' static reconstructor with the
runner's own MMSE optimum by their expected field residual under the runner's statistics
(no seed enters it). Correct mini products, built by the pipeline at 30°, 45°, 60° and
85°, pass it; the same products degraded in three unrelated ways — a gain error of either
sign, a random perturbation of every entry, one LGS's slopes partly ignored — each scaled
so that its model residual is exactly 10 % above the correct one's, fail it at every one
of these elevations. The degradation is sized with the runner's own residual model (the
quantity the check reads), so the test states what the threshold guarantees: the
correct curve lies below it, 1.1 × the curve above it. One degraded product also goes
through the whole gate at 30°, the elevation where the margin is smallest, and is
rejected by that named check.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.runner.gate import (
    GateThresholds,
    reference_model_ratio,
    runner_options,
    validate_products,
)
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.mmse_reference import expected_residual, runner_statistics
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from tests.conftest import gate_store_with

ELEVATIONS = (30.0, 45.0, 60.0, 85.0)
DEGRADATION = 1.10


@pytest.fixture(scope="module")
def store(mini_cfg, gate_store, tmp_path_factory):
    """The session's gate store with the gate's products added at the other elevations."""
    return gate_store_with(mini_cfg, gate_store, tmp_path_factory.mktemp("ratio"), ELEVATIONS)


def _statistics(cfg, elevation):
    opt = runner_options(cfg, RunnerOptions(oversampling=int(cfg.validation.oversampling)))
    pm = PhysicalModel(cfg, zenith_angle_deg=zenith_from_elevation(elevation), seed=0, options=opt)
    return runner_statistics(pm)


def _degraded(stats, b, mc, direction, factor):
    """``Mc + t·E`` with ``t > 0`` such that its model residual is ``factor`` × that of
    ``Mc`` (the squared residual is a quadratic in ``t``: three evaluations fix it)."""
    j2 = [expected_residual(stats, b @ (mc + t * direction)) ** 2 for t in (0.0, 1.0, -1.0)]
    a, c = j2[0], 0.5 * (j2[1] + j2[2]) - j2[0]
    bl = 0.5 * (j2[1] - j2[2])
    t = (-bl + math.sqrt(bl * bl + 4.0 * c * (factor**2 - 1.0) * a)) / (2.0 * c)
    return mc + t * direction


def _directions(mc, cfg, rng):
    lgs = [w for w in cfg.wfs if w.kind == "lgs"]
    n = mc.shape[1] // len(lgs)
    drop = np.zeros_like(mc)
    drop[:, :n] = -mc[:, :n]  # LGS 1's slopes weighted down
    noise = rng.standard_normal(mc.shape) * np.linalg.norm(mc, axis=1, keepdims=True)
    return {"gain_up": mc, "gain_down": -mc, "random": noise / math.sqrt(mc.shape[1]),
            "lgs1_ignored": drop}  # fmt: skip


@pytest.mark.parametrize("elevation", ELEVATIONS)
def test_the_model_check_passes_correct_and_rejects_10_percent_worse(mini_cfg, store, elevation):
    th = GateThresholds.from_config(mini_cfg).max_reference_model_residual_ratio
    products = load_products(mini_cfg, store, elevation, ngs_loops=False)
    stats = _statistics(mini_cfg, elevation)
    good = reference_model_ratio(stats, products)
    assert 1.0 < good["ratio"] <= th, (elevation, good["ratio"])
    b = products.m2c_blockdiag()
    rng = np.random.default_rng(18)
    for name, e in _directions(products.mc, mini_cfg, rng).items():
        bad = dataclasses.replace(products, mc=_degraded(stats, b, products.mc, e, DEGRADATION))
        r = reference_model_ratio(stats, bad)
        assert r["ratio"] == pytest.approx(DEGRADATION * good["ratio"], rel=1e-9), name
        assert r["ratio"] > th, (elevation, name, r["ratio"], th)


def test_a_10_percent_worse_product_fails_the_whole_gate_at_30_degrees(mini_cfg, store):
    elevation = 30.0
    products = load_products(mini_cfg, store, elevation)
    stats = _statistics(mini_cfg, elevation)
    b = products.m2c_blockdiag()
    mc = _degraded(stats, b, products.mc, products.mc, DEGRADATION)  # a gain 21 % too high
    bad = dataclasses.replace(products, mc=mc, h=np.eye(mc.shape[0]) - mc @ products.d_dm)
    opt = runner_options(mini_cfg, RunnerOptions(oversampling=mini_cfg.validation.oversampling))
    report, _ = validate_products(mini_cfg, bad, elevation_deg=elevation, seed=3, options=opt)
    failed = {c.name for c in report.failed}
    assert "reference_model_residual_ratio" in failed, report.summary()
