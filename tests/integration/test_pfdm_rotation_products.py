"""The PFDM rotation condition in the products: the post-focal DM blocks and Π of a node
at angle ρ are those of DMs configured as rotated by ρ; M4 and the layers do not move;
Π fits the ideal DM surfaces with the rotated DM."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store

RHO = 4.0  # deg


def _build(cfg, node, store):
    items = plan(cfg, default_graph(), store, ["interaction", "virtual_to_physical"], [node])
    run_plan(cfg, items, store, make_executor(serial=True))
    return {it.stage.name: store.read(it.key) for it in items}


@pytest.mark.slow
def test_rotation_condition_equals_a_configured_rotation(mini_cfg, gate_store, tmp_path):
    node = {"elevation_deg": 60.0, "pfdm_rotation_deg": RHO}
    got = _build(mini_cfg, node, Store(tmp_path / "a"))
    dms = tuple(
        dm
        if dm.name == "M4"
        else dm.model_copy(
            update={"misregistration": dm.misregistration.model_copy(update={"rotation_deg": RHO})}
        )
        for dm in mini_cfg.dms
    )
    ref_cfg = mini_cfg.model_copy(update={"dms": dms})
    ref = _build(ref_cfg, {"elevation_deg": 60.0}, Store(tmp_path / "b"))
    assert elevation_nodes(mini_cfg) == [{"elevation_deg": 60.0}]
    plain = _build(mini_cfg, {"elevation_deg": 60.0}, gate_store)  # cached: built by the gate
    g, r, p = (x["interaction"].datasets for x in (got, ref, plain))
    for name in g:
        if name.startswith("dm/") and name.endswith("/modal"):
            np.testing.assert_allclose(g[name].data, r[name].data, rtol=0, atol=1e-12)
            moved = not np.allclose(g[name].data, p[name].data)
            assert moved == ("/M4/" not in name), name
    pi = got["virtual_to_physical"]
    assert got["virtual_to_physical"].conditions == {"pfdm_rotation_deg": RHO}
    np.testing.assert_array_equal(pi.datasets["M4/Pi"].data, np.eye(len(pi.datasets["M4/Pi"].data)))
    for dm in ("DM2", "DM1"):
        np.testing.assert_allclose(
            pi.datasets[f"{dm}/Pi"].data,
            ref["virtual_to_physical"].datasets[f"{dm}/Pi"].data,
            rtol=0,
            atol=1e-12,
        )
        assert not np.allclose(
            pi.datasets[f"{dm}/Pi"].data, np.eye(len(pi.datasets[f"{dm}/Pi"].data))
        )
