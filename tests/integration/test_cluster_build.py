"""Nodes as independent tasks on a dask.distributed cluster of two worker processes.

One cluster (a scheduler here, two nanny-managed worker processes declaring 256 MiB and
4 GiB as their ``MEMORY`` resource) serves every test: two elevation nodes of mini built
concurrently into one store equal a serial build bit for bit; a task declaring more than
the small worker's memory runs on the big one; a worker killed (deterministically, by a
hook of its own) after writing a product's temporary file leaves no product and no
catalog entry, and the rebuild completes; a placement no worker can hold is refused
(exit 2 through the CLI).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import EXE, HANG_GUARD_S, run

distributed = pytest.importorskip("distributed")
pytestmark = pytest.mark.slow

TARGETS = ("reconstructor",)
NODES = [{"elevation_deg": 50.0}, {"elevation_deg": 60.0}]
SMALL = 256 * 2**20
BIG = 4 * 2**30
KILL_FLAG = "MORFEO_TEST_KILL_FLAG"
HERE = "tests.integration.test_cluster_build"


# ----------------------------------------------------------------- graphs the workers load


def _with_estimate(memory_bytes: float):
    from morfeo_calib.pipeline.graph import StageGraph
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.pipeline.stage import Estimate

    stages = []
    for st in default_graph().order(None):
        if st.name == "reconstructor":
            st = dataclasses.replace(st, estimate=lambda cfg: Estimate(memory_bytes=memory_bytes))
        stages.append(st)
    return StageGraph(stages)


def big_graph():
    """The default graph with the reconstructor declaring 1 GiB (more than SMALL)."""
    return _with_estimate(2**30)


def huge_graph():
    """The default graph with the reconstructor declaring 1 TiB (more than any worker)."""
    return _with_estimate(2**40)


def killing_graph():
    """The default graph; in a worker of the test cluster (which has the flag's path in
    its environment) the first reconstructor write kills the worker: its temporary file
    is complete and fsynced, the rename and the catalog update are not done."""
    import morfeo_calib.products.store as store_mod
    from morfeo_calib.pipeline.registry import default_graph

    if KILL_FLAG not in os.environ or getattr(store_mod, "_test_kill_hook", False):
        return default_graph()
    real = store_mod.stage_product
    flag = Path(os.environ[KILL_FLAG])

    def stage_then_die(product, final):
        staged = real(product, final)
        if product.product == "reconstructor" and not flag.exists():
            flag.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return staged

    store_mod.stage_product = stage_then_die
    store_mod._test_kill_hook = True
    return default_graph()


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    import dask
    from distributed import Nanny, Scheduler, SpecCluster

    flag = tmp_path_factory.mktemp("kill") / "killed"

    def worker(memory):
        return {
            "cls": Nanny,
            "options": {
                "nthreads": 1,
                "resources": {"MEMORY": memory},
                "memory_limit": BIG,
                "env": {KILL_FLAG: str(flag)},
            },
        }

    # a lost worker fails its task at once (the default retries it 3 times)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        spec = SpecCluster(
            scheduler={"cls": Scheduler, "options": {"dashboard": False}},
            workers={"small": worker(SMALL), "big": worker(BIG)},
        )
        client = distributed.Client(spec)
        client.wait_for_workers(2, timeout=300)  # hang guard, not a threshold
        try:
            yield spec, client, flag
        finally:
            client.close()
            spec.close()


def _addresses(client):
    info = client.scheduler_info()["workers"]
    return {w["resources"]["MEMORY"]: addr for addr, w in info.items()}


@pytest.fixture(scope="module")
def serial_store(tmp_path_factory):
    """The two nodes built serially by the CLI, in a process with the environment dask
    gives its worker processes (``distributed.nanny.pre-spawn-environ``: one BLAS
    thread), so that the bits compare: BLAS rounding depends on its thread count."""
    import dask

    root = tmp_path_factory.mktemp("serial")
    env = {**os.environ, **{k: str(v) for k, v in dask.config.get(
        "distributed.nanny.pre-spawn-environ").items()}}  # fmt: skip
    r = subprocess.run(
        [EXE, "build", *TARGETS, "--config", str(MINI), "--store", str(root),
         "--elevations", "50:60:10"],
        capture_output=True, text=True, env=env, timeout=HANG_GUARD_S,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr + r.stdout
    return root


def _checksums(root):
    from morfeo_calib.products.store import Store

    return {e.key: e.datasets for e in Store(root).entries()}


def _build(client, root, factory="morfeo_calib.pipeline.registry:default_graph", nodes=NODES):
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.cluster import NodeSpec, load_graph, run_tasks, split_tasks
    from morfeo_calib.products.store import Store

    cfg = load_config(MINI)
    store = Store(root)
    spec = NodeSpec(TARGETS)
    tasks = split_tasks(cfg, load_graph(factory), store, spec, nodes)
    return tasks, run_tasks(client, cfg, store, tasks, graph_factory=factory)


# -------------------------------------------------------------------------------- tests


def test_two_nodes_on_two_worker_processes_equal_a_serial_build(cluster, serial_store, tmp_path):
    _, client, _ = cluster
    tasks, report = _build(client, tmp_path / "store")
    # the node-independent modal bases once, then one task per elevation
    assert [t.name for t in tasks] == ["shared", '{"elevation_deg":50.0}', '{"elevation_deg":60.0}']
    assert report.results["shared"]["computed"] and len(report.computed) == 5
    workers = set(_addresses(client).values())
    for r in report.results.values():
        assert r["worker"] in workers and r["pid"] != os.getpid()
    for t in tasks[1:]:  # each node found the shared product in the store
        assert len(report.results[t.name]["cached"]) == 1
    assert _checksums(tmp_path / "store") == _checksums(serial_store)
    from morfeo_calib.products.store import Store

    assert Store(tmp_path / "store").verify() == []
    # built again: nothing to do, nothing submitted
    tasks, report = _build(client, tmp_path / "store")
    assert all(t.n_build == 0 for t in tasks) and report.results == {}


def test_a_task_too_big_for_a_worker_runs_on_the_one_that_declares_enough(cluster, tmp_path):
    _, client, _ = cluster
    # one node: a single task (modal bases, layer interaction, reconstructor) of 1 GiB
    tasks, report = _build(client, tmp_path / "store", f"{HERE}:big_graph", NODES[:1])
    assert [t.memory_bytes for t in tasks] == [2**30]
    assert report.results[tasks[0].name]["worker"] == _addresses(client)[BIG]
    assert len(report.computed) == 3


def test_a_killed_worker_leaves_no_product_and_the_rebuild_completes(
    cluster, serial_store, tmp_path
):
    from morfeo_calib.pipeline.cluster import WorkerLost
    from morfeo_calib.products.store import Store

    _, client, flag = cluster
    assert not flag.exists()
    root = tmp_path / "store"
    with pytest.raises(WorkerLost) as err:
        _build(client, root, f"{HERE}:killing_graph")
    assert flag.exists() and err.value.exit_code == 5
    assert "died while building" in str(err.value) and "rerun" in str(err.value)
    st = Store(root)
    # nothing half-written: no temporary, no orphan, every catalogued product verifies
    assert list(root.rglob(".*.tmp")) == [] and st.orphans() == []
    assert st.verify() == []
    killed_pid = int(flag.read_text())
    assert not Path(f"/proc/{killed_pid}").exists()
    serial = _checksums(serial_store)
    built = _checksums(root)
    assert set(built) < set(serial)  # the killed node's reconstructor is missing
    assert all(built[k] == serial[k] for k in built)
    _, report = _build(client, root, f"{HERE}:killing_graph")  # the flag is set: no kill
    assert _checksums(root) == serial
    assert 1 <= len(report.computed) < len(serial)  # only what was missing


def test_no_worker_big_enough_is_refused_before_anything_runs(cluster, tmp_path):
    from morfeo_calib.pipeline.cluster import PlacementError

    _, client, _ = cluster
    with pytest.raises(PlacementError) as err:
        _build(client, tmp_path / "store", f"{HERE}:huge_graph", NODES[:1])
    assert err.value.exit_code == 2
    assert "needs ≈ 1.02e+03 GiB but the largest worker of the cluster declares 4 GiB" in str(
        err.value
    )
    assert _checksums(tmp_path / "store") == {}


def test_cli_local_cluster_too_small_for_a_stage_is_exit_2(tmp_path):
    # a 3 MiB budget passes the whole-build check (the reconstructor needs 2.07 MiB) but
    # two workers declare 1.5 MiB each: refused before any worker starts
    cfg = tmp_path / "mini.yaml"
    cfg.write_text(mutated_yaml(MINI, lambda d: d["compute"].update(memory_limit_gib=0.003)))
    r = run("build", "reconstructor", "--config", str(cfg), "--store", str(tmp_path / "s"),
            "--cluster", "local", "--workers", "2")  # fmt: skip
    assert r.returncode == 2, r.stderr + r.stdout
    assert "needs ≈ 0.00202 GiB but the largest worker of the cluster declares 0.0015 GiB" in (
        r.stderr
    ), r.stderr
    assert "Traceback" not in r.stderr
    from morfeo_calib.products.store import Store

    assert Store(tmp_path / "s").entries() == []


SCHEDULER_PID = "MORFEO_TEST_SCHEDULER_PID"


def scheduler_killing_graph():
    """The default graph; in a worker with the scheduler's pid in its environment, the
    first product write (the modal bases) kills the scheduler (its temporary written)."""
    import morfeo_calib.products.store as store_mod
    from morfeo_calib.pipeline.registry import default_graph

    if SCHEDULER_PID not in os.environ or getattr(store_mod, "_test_kill_hook", False):
        return default_graph()
    real = store_mod.stage_product

    def stage_then_kill_scheduler(product, final):
        staged = real(product, final)
        os.kill(int(os.environ[SCHEDULER_PID]), signal.SIGKILL)
        signal.pause()  # the worker waits, as a long stage would, until it is stopped
        return staged

    store_mod.stage_product = stage_then_kill_scheduler
    store_mod._test_kill_hook = True
    return default_graph()


def test_the_scheduler_gone_mid_build_is_a_clear_error_and_no_partial_product(tmp_path):
    import socket

    from morfeo_calib.pipeline.cluster import SchedulerLost, connect
    from morfeo_calib.products.store import Store

    with socket.socket() as s:  # a free port for the scheduler
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    py = [sys.executable, "-m"]
    sched = subprocess.Popen([*py, "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                              "--port", str(port), "--no-dashboard"],
                             stderr=subprocess.DEVNULL)  # fmt: skip
    worker = None
    try:
        client = connect(address, timeout_s=120)  # hang guard, not a threshold
        worker = subprocess.Popen([*py, "distributed.cli.dask_worker", address, "--nthreads", "1",
                                   "--no-dashboard", "--no-nanny", "--resources", f"MEMORY={BIG}"],
                                  env={**os.environ, SCHEDULER_PID: str(sched.pid)},
                                  stderr=subprocess.DEVNULL)  # fmt: skip
        client.wait_for_workers(1, timeout=300)
        root = tmp_path / "store"
        with pytest.raises(SchedulerLost) as err:
            _build(client, root, f"{HERE}:scheduler_killing_graph", NODES[:1])
        assert err.value.exit_code == 2
        assert str(err.value).startswith("lost the dask scheduler while building")
        assert "\n" not in str(err.value)
        assert sched.wait(timeout=60) == -signal.SIGKILL
        client.close()
    finally:
        sched.kill()
        if worker is not None:
            worker.kill()
            worker.wait(timeout=60)
    st = Store(root)  # opening the store removes the dead worker's temporary
    assert list(root.rglob(".*.tmp")) == [] and st.orphans() == []
    assert st.entries() == [] and st.verify() == []
