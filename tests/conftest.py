"""Shared fixtures: the two shipped configurations and a YAML mutation helper."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "data" / "configs"
MINI = CONFIGS / "mini.yaml"
MORFEO = CONFIGS / "morfeo.yaml"


@pytest.fixture(scope="session")
def mini_path() -> Path:
    return MINI


@pytest.fixture(scope="session")
def morfeo_path() -> Path:
    return MORFEO


@pytest.fixture(scope="session")
def mini_cfg():
    from morfeo_calib.config import load_config

    return load_config(MINI)


@pytest.fixture(scope="session")
def morfeo_cfg():
    from morfeo_calib.config import load_config

    return load_config(MORFEO)


def mutated_yaml(path: Path, mutate) -> str:
    """The YAML text of ``path`` after ``mutate(data)`` edits the parsed mapping in place."""
    data = yaml.safe_load(path.read_text())
    mutate(data)
    return yaml.safe_dump(data, sort_keys=False)


@pytest.fixture(scope="session")
def gate_store(mini_cfg, tmp_path_factory):
    """The mini products the validation gate runs (``GATE_STAGES``: HO chain, LO loop with
    its multirate tables, Ref loop), built once per session by the pipeline (~20 s).
    Tests that alter products work on a copy."""
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import GATE_STAGES

    store = Store(tmp_path_factory.mktemp("gate_store"))
    items = plan(mini_cfg, default_graph(), store, GATE_STAGES, elevation_nodes(mini_cfg))
    run_plan(mini_cfg, items, store, make_executor(workers=2))
    return store


@pytest.fixture(scope="session")
def full_build(mini_cfg, tmp_path_factory):
    """Every mini product at the configuration's elevation, built once per session from
    an empty store by the pipeline with the read tracer on (a traced build computes the
    same products; the tracer records each stage's undeclared reads instead of failing).
    ``(store, items, report, trace)``; tests that alter products work on a copy."""
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    store = Store(tmp_path_factory.mktemp("full_store"))
    trace: dict[str, set[str]] = {}
    items = plan(mini_cfg, default_graph(), store, nodes=elevation_nodes(mini_cfg), trace=trace)
    report = run_plan(mini_cfg, items, store, make_executor(workers=2), trace=trace)
    return store, items, report, trace


@pytest.fixture(scope="session")
def full_gate_store(mini_cfg, gate_store, tmp_path_factory):
    """A copy of ``gate_store`` with every other stage of mini's node built into it (the
    degraded command matrices, the NCPA LUT, the Ref gain table: a few seconds): every
    product of the node. Tests that alter products work on a copy."""
    import shutil

    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    store = Store(shutil.copytree(gate_store.root, tmp_path_factory.mktemp("full_gate") / "s"))
    items = plan(mini_cfg, default_graph(), store, None, elevation_nodes(mini_cfg))
    run_plan(mini_cfg, items, store, make_executor(workers=1))
    return store


@pytest.fixture(scope="session")
def full_gate_report(mini_cfg, full_gate_store):
    """``validate`` of every product of mini's node at its own elevation (60°), seed 0."""
    from morfeo_calib.runner.gate import validate

    return validate(mini_cfg, full_gate_store, 60.0, seed=0)


def gate_store_with(cfg, gate_store, directory: Path, elevations) -> object:
    """A copy of the session's ``gate_store`` in ``directory`` with the gate's products
    (``GATE_STAGES``) added at the elevation nodes ``elevations`` [deg]."""
    import shutil

    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store
    from morfeo_calib.runner.loop import GATE_STAGES

    store = Store(shutil.copytree(gate_store.root, directory / "s"))
    nodes = [{"elevation_deg": float(e)} for e in elevations]
    run_plan(cfg, plan(cfg, default_graph(), store, GATE_STAGES, nodes), store,
             make_executor(workers=2))  # fmt: skip
    return store


@pytest.fixture(scope="session")
def ncpa_store(mini_cfg, gate_store, tmp_path_factory):
    """A copy of the session's ``gate_store`` with the NCPA LUT and the Ref gain table
    (``ncpa_lut``, ``ref_gain_lut``), which the gate judges when a store holds them.
    Tests that alter products work on a copy or put the original back."""
    import shutil

    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    store = Store(shutil.copytree(gate_store.root, tmp_path_factory.mktemp("ncpa") / "s"))
    items = plan(mini_cfg, default_graph(), store, ["ncpa_lut", "ref_gain_lut"], [{}])
    run_plan(mini_cfg, items, store, make_executor(workers=1))
    return store
