"""``schedule build``: the missing HO nodes as independent dask tasks on worker processes;
a node already in the store is not recomputed (checked through its keys and the catalog).
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from tests.conftest import MINI

pytest.importorskip("distributed")

NIGHT = "2026-12-17"
TARGET = (60, -30)


def invoke(*args):
    r = CliRunner().invoke(app, [str(a) for a in args])
    return r.exit_code, r.output


def _args(store, end):
    return ("schedule", "build", "--config", MINI, "--target", *TARGET, "--night", NIGHT,
            "--store", store, "--start", "2026-12-18T03:00", "--end", end,
            "--cluster", "local", "--workers", "2")  # fmt: skip


def _ho_keys(store, end):
    """The HO nodes of the window and, per node, its product keys and what is missing."""
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.schedule.geometry import Target
    from morfeo_calib.schedule.products import NodeCatalog
    from morfeo_calib.schedule.timeline import night_plan

    cfg = load_config(MINI)
    catalog = NodeCatalog(cfg, default_graph(), Store(store))
    p = night_plan(cfg, Target.from_degrees(*TARGET), NIGHT, "2026-12-18T03:00", end)
    return [catalog.summary("ho", n) for n in p.nodes("ho")]


@pytest.mark.slow
def test_schedule_build_adds_only_the_missing_node(tmp_path):
    from morfeo_calib.products.store import Store

    store = tmp_path / "store"
    code, text = invoke(*_args(store, "2026-12-18T03:02"))
    assert code == 0, text
    assert "HO: 1 nodes, 1 to build" in text, text
    first = {e.key: e.created_utc for e in Store(store).entries()}
    (node1,) = _ho_keys(store, "2026-12-18T03:02")
    assert node1["in_store"] and set(node1["missing"]) == set()

    nodes = _ho_keys(store, "2026-12-18T03:08")
    assert len(nodes) == 2
    old, new = (n for n in nodes) if nodes[0]["in_store"] else reversed(nodes)
    assert old["in_store"] and not new["in_store"]
    expected = set(new["missing"])
    # the second node shares the fixed-frame products with the first: not all missing
    assert 0 < len(expected) < new["n_products"]

    code, text = invoke(*_args(store, "2026-12-18T03:08"))
    assert code == 0, text
    assert "HO: 2 nodes, 1 to build" in text, text
    after = {e.key: e.created_utc for e in Store(store).entries()}
    # the first node's products untouched (same catalog entries), the new ones exactly
    # the second node's missing keys
    assert {k: after[k] for k in first} == first
    assert set(after) - set(first) == expected
    assert f"{len(expected)} built in 1 task" in text, text
    assert Store(store).verify() == []
    assert all(n["in_store"] for n in _ho_keys(store, "2026-12-18T03:08"))
