"""LO / Ref reconstructors and the multirate look-up tables, built through the pipeline
on mini.yaml and read back from the catalog by validity pattern."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.tomography.truth import ref_interaction

TARGETS = ["lo_reconstructor", "ref_reconstructor", "multirate_lut"]


@pytest.fixture(scope="module")
def store(mini_cfg, tmp_path_factory):
    st = Store(tmp_path_factory.mktemp("ngs"))
    run_plan(mini_cfg, plan(mini_cfg, default_graph(), st, TARGETS), st, make_executor(workers=2))
    return st


PATTERNS = [list(p) for p in itertools.product([True, False], repeat=3) if any(p)]


@pytest.mark.parametrize("loop", ["lo", "ref"])
def test_every_validity_pattern_is_catalogued(store, loop):
    for p in PATTERNS:
        entry = store.lookup("multirate_lut", {"loop": loop, "validity": p})
        assert entry.conditions["validity"] == p
    with pytest.raises(ProductNotFoundError):
        store.lookup("multirate_lut", {"loop": loop, "validity": [False, False, False]})


def test_lo_patterns_reconstruct_exactly_what_they_claim(store):
    full = store.read(store.entries("lo_reconstructor")[0].key)
    d = full.datasets["D"].data
    n_modes = d.shape[1]
    rng = np.random.default_rng(7)
    for p in PATTERNS:
        prod = store.read(store.lookup("multirate_lut", {"loop": "lo", "validity": p}).key)
        r = prod.datasets["R"].data
        observed = set(prod.datasets["observed"].data.tolist())
        # Noise-free input made of the modes this pattern claims to observe.
        x = np.where(np.isin(np.arange(n_modes), list(observed)), rng.standard_normal(n_modes), 0)
        est = r @ (d @ x)
        for k in range(n_modes):
            if k in observed:
                assert est[k] == pytest.approx(x[k], abs=1e-10), (p, k)
            else:
                assert est[k] == 0.0, (p, k)
    # One full-aperture NGS gives tip-tilt only; all three give every LO mode.
    one = store.read(
        store.lookup("multirate_lut", {"loop": "lo", "validity": [True, False, False]}).key
    )
    assert set(one.datasets["observed"].data.tolist()) == {0, 1}
    all3 = store.read(store.lookup("multirate_lut", {"loop": "lo", "validity": [True] * 3}).key)
    assert len(all3.datasets["observed"].data) == n_modes


def test_ref_patterns_reconstruct_exactly_what_they_claim(mini_cfg, store):
    full = store.read(store.entries("ref_reconstructor")[0].key)
    d, _, _ = ref_interaction(mini_cfg)
    rng = np.random.default_rng(8)
    x = rng.standard_normal(d.shape[1])
    for p in PATTERNS:
        prod = store.read(store.lookup("multirate_lut", {"loop": "ref", "validity": p}).key)
        obs = prod.datasets["observed"].data
        est = prod.datasets["R"].data @ (d @ x)
        mask = np.zeros(d.shape[1], bool)
        mask[obs] = True
        # Exact on the kept modes when only those are present; zero rows elsewhere.
        x_obs = np.where(mask, x, 0.0)
        np.testing.assert_allclose(prod.datasets["R"].data @ (d @ x_obs), x_obs, atol=1e-9)
        assert np.all(est[~mask] == 0.0)
    assert full.datasets["R"].data.shape[1] == d.shape[0]


def test_lo_combiner_and_dc_weights(mini_cfg, store):
    full = store.read(store.entries("lo_reconstructor")[0].key)
    assert {f"combiner/{dm.name}" for dm in mini_cfg.dms} <= set(full.datasets)
    w = full.datasets["dc_weights"].data
    assert w.shape == (3,) and w.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("loop", ["lo", "ref"])
def test_every_degraded_ngs_reconstructor_is_well_conditioned(store, loop):
    for p in PATTERNS:
        prod = store.read(store.lookup("multirate_lut", {"loop": loop, "validity": p}).key)
        cond = prod.metadata["diagnostics"]["condition_number"]
        assert cond is not None and cond < 1e4, (loop, p, cond)


def test_selector_from_the_catalog_picks_each_cycle_s_matrix(store):
    from morfeo_calib.multirate.catalog import lut_from_store

    lut = lut_from_store(store, "lo", 3)
    for p in PATTERNS:
        e = store.lookup("multirate_lut", {"loop": "lo", "validity": p})
        np.testing.assert_array_equal(lut.select(p), store.read(e.key).datasets["R"].data)
    assert not lut.select([False, False, False]).any()
