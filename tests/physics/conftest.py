"""Fixtures of the physics tests: a mini store with the HO and NGS loops' products."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ngs_loop_store(gate_store):
    """The mini products of the HO, LO and Ref loops (the session's ``gate_store``)."""
    return gate_store


@pytest.fixture(scope="session")
def ngs_loop_products(mini_cfg, ngs_loop_store):
    """:class:`~morfeo_calib.runner.loop.LoopProducts` at the configuration's elevation."""
    from morfeo_calib.runner.loop import load_products

    return load_products(mini_cfg, ngs_loop_store, 90.0 - mini_cfg.atmosphere.zenith_angle_deg)
