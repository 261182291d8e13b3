"""Fixtures of the physics tests: a mini store with the HO and NGS loops' products."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ngs_loop_store(mini_cfg, tmp_path_factory):
    """The mini products of the HO, LO and Ref loops, built by the pipeline (~20 s)."""
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import GATE_STAGES

    store = Store(tmp_path_factory.mktemp("ngs_loop_store"))
    items = plan(mini_cfg, default_graph(), store, GATE_STAGES, elevation_nodes(mini_cfg))
    run_plan(mini_cfg, items, store, make_executor(workers=2))
    return store


@pytest.fixture(scope="session")
def ngs_loop_products(mini_cfg, ngs_loop_store):
    """:class:`~morfeo_calib.runner.loop.LoopProducts` at the configuration's elevation."""
    from morfeo_calib.runner.loop import load_products

    return load_products(mini_cfg, ngs_loop_store, 90.0 - mini_cfg.atmosphere.zenith_angle_deg)
