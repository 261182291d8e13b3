"""Correct products pass the gate at every elevation (issue 18: no false positive).

Products built by the pipeline at 30°, 45°, 60° and 85° elevation, validated at their
own elevation with every check (algebraic, closed loop with the LGS-only disturbances,
paired reference). The default run checks the hardest elevation (30°, where a 0.0186
Strehl once failed the correct products) on one seed; the sweep of the issue's
acceptance — eight seeds at each elevation — is ``heavy`` (``make test-heavy``), and
``make bench`` records the margins of the mini gate in bench/results/runner.json.
"""

from __future__ import annotations

import pytest

from morfeo_calib.runner.gate import validate
from tests.conftest import gate_store_with

ELEVATIONS = (30.0, 45.0, 60.0, 85.0)


@pytest.fixture(scope="module")
def store(mini_cfg, gate_store, tmp_path_factory):
    """The session's gate store (60°) with the other elevation nodes added."""
    return gate_store_with(mini_cfg, gate_store, tmp_path_factory.mktemp("elev"), ELEVATIONS)


def _passes(cfg, store, elevation, seed):
    r = validate(cfg, store, elevation, seed=seed)
    worst = sorted(r.checks, key=lambda c: c.relative_margin)[:3]
    assert r.passed, (elevation, seed, r.summary())
    assert r.run["loop_run"] and "reference_residual_ratio" in {c.name for c in r.checks}
    return worst


@pytest.fixture(scope="module")
def store_30(mini_cfg, gate_store, tmp_path_factory):
    """The session's gate store (60°) with the 30° node added."""
    return gate_store_with(mini_cfg, gate_store, tmp_path_factory.mktemp("elev30"), [30.0])


def test_correct_products_pass_at_30_degrees(mini_cfg, store_30):
    _passes(mini_cfg, store_30, 30.0, 0)


@pytest.mark.heavy
@pytest.mark.parametrize("elevation", ELEVATIONS)
@pytest.mark.parametrize("seed", [0, 1])
def test_correct_products_pass_at_every_elevation(mini_cfg, store, elevation, seed):
    _passes(mini_cfg, store, elevation, seed)


@pytest.mark.heavy
@pytest.mark.parametrize("elevation", ELEVATIONS)
@pytest.mark.parametrize("seed", range(2, 8))
def test_correct_products_pass_on_eight_seeds(mini_cfg, store, elevation, seed):
    _passes(mini_cfg, store, elevation, seed)
