"""Cluster configuration and task placement: the ``compute.slurm`` section (validated,
turned into a dask-jobqueue SLURMCluster without submitting anything, its job script
printed by ``build --cluster slurm --dry-run``) and the memory placement rules."""

from __future__ import annotations

import math

import pytest

from morfeo_calib.config.loader import parse_config
from morfeo_calib.errors import ConfigError, MorfeoError
from morfeo_calib.pipeline.cluster import NodeTask, PlacementError, placements, worker_memory
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run

SLURM = {
    "queue": "ao-long",
    "account": "morfeo",
    "cores": 8,
    "processes": 2,
    "memory_gib": 32,
    "walltime": "02:30:00",
    "jobs": 3,
    "job_extra_directives": ["--constraint=skylake"],
    "job_script_prologue": ["module load python/3.11"],
}


def _cfg_text(**slurm):
    return mutated_yaml(MINI, lambda d: d["compute"].update(slurm={**SLURM, **slurm}))


def _problem(**slurm):
    with pytest.raises(ConfigError) as ei:
        parse_config(_cfg_text(**slurm), "t.yaml")
    assert ei.value.exit_code == 2
    (p,) = ei.value.problems
    return p


@pytest.mark.parametrize(
    "field, value",
    [
        ("walltime", "2h"),
        ("walltime", "02:75:00"),
        ("cores", 0),
        ("memory_gib", -4),
        ("queue", ""),
        ("queue", "a queue; rm -rf"),
        ("jobs", 0),
    ],
)
def test_bad_slurm_fields_name_the_field_and_the_value(field, value):
    p = _problem(**{field: value})
    assert p.path == f"compute.slurm.{field}" and p.value == value


def test_more_processes_than_cores_is_refused():
    p = _problem(cores=2, processes=4)
    assert p.path == "compute.slurm" and "processes (4) must not exceed cores (2)" in p.message


def test_unknown_slurm_key_is_refused():
    p = _problem(partition="x")
    assert p.path == "compute.slurm.partition"


def test_slurm_cluster_object_without_submitting():
    pytest.importorskip("dask_jobqueue")
    from morfeo_calib.pipeline.clusters import slurm_cluster

    cfg = parse_config(_cfg_text(), "t.yaml")
    cluster = slurm_cluster(cfg)
    try:
        script = cluster.job_script()
        assert len(cluster.workers) == 0  # nothing submitted
    finally:
        cluster.close()
    for line in (
        "#SBATCH -p ao-long",
        "#SBATCH -A morfeo",
        "#SBATCH --cpus-per-task=8",
        "#SBATCH -t 02:30:00",
        "#SBATCH --constraint=skylake",
        "module load python/3.11",
    ):
        assert line in script, script
    # two worker processes per job, each declaring half of the 32 GiB as its MEMORY
    assert "--nworkers 2" in script and f"--resources MEMORY={16 * 2**30}" in script
    assert "#SBATCH --mem=32G" in script or "#SBATCH --mem=34G" in script, script


def test_cli_dry_run_prints_the_job_script(tmp_path):
    pytest.importorskip("dask_jobqueue")
    cfg = tmp_path / "mini.yaml"
    cfg.write_text(_cfg_text())
    r = run("build", "reconstructor", "--config", str(cfg), "--store", str(tmp_path / "s"),
            "--cluster", "slurm", "--dry-run")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "SLURM job script (3 jobs of 2 workers)" in r.stdout
    assert "#SBATCH -p ao-long" in r.stdout and "dask_worker" in r.stdout
    assert not (tmp_path / "s").exists()


def test_cli_slurm_without_a_section_is_exit_2(tmp_path):
    r = run("build", "--config", str(MINI), "--store", str(tmp_path / "s"),
            "--cluster", "slurm", "--dry-run")  # fmt: skip
    assert r.returncode == 2 and "needs a compute.slurm section" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (("--cluster", "pbs"), "--cluster must be one of local, slurm (got 'pbs')"),
        (("--cluster", "local", "--scheduler", "tcp://127.0.0.1:9"), "not both"),
        (("--cluster", "local", "--workers", "0"), "--workers must be in [1, 1024] (got 0)"),
    ],
)
def test_cli_bad_cluster_options_are_exit_2(tmp_path, args, message):
    r = run("build", "--config", str(MINI), "--store", str(tmp_path / "s"), *args)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "s").exists()


# ------------------------------------------------------------------------- placement


def _task(name, gib):
    return NodeTask(name, {}, None, gib * 2**30, 0.0, 1)


def test_declared_memory_resource_places_through_resources():
    workers = {"a": {"resources": {"MEMORY": 2 * 2**30}}, "b": {"resources": {"MEMORY": 2**33}}}
    where = placements([_task("small", 1), _task("big", 4)], workers)
    # dask places a task needing a resource only on workers declaring enough of it
    assert where == {
        "small": {"resources": {"MEMORY": 2**30}},
        "big": {"resources": {"MEMORY": 2**32}},
    }


def test_memory_limit_places_through_worker_restrictions():
    workers = {"a": {"memory_limit": 2 * 2**30}, "b": {"memory_limit": 2**33}, "c": {}}
    assert worker_memory(workers["c"]) == (math.inf, False)
    where = placements([_task("big", 4)], workers)
    assert where == {"big": {"workers": ["b", "c"], "allow_other_workers": False}}


def test_a_task_no_worker_can_hold_is_refused():
    workers = {"a": {"resources": {"MEMORY": 2**30}}}
    with pytest.raises(PlacementError) as ei:
        placements([_task('{"elevation_deg":60.0}', 14.2)], workers)
    assert isinstance(ei.value, MorfeoError) and ei.value.exit_code == 2
    assert "needs ≈ 14.2 GiB but the largest worker of the cluster declares 1 GiB" in str(ei.value)
    with pytest.raises(PlacementError, match="has no worker"):
        placements([_task("x", 1)], {})


def test_failures_in_workers_map_to_their_exit_codes():
    from concurrent.futures import CancelledError

    from distributed.comm.core import CommClosedError
    from distributed.scheduler import KilledWorker

    from morfeo_calib.pipeline.build import StageFailed
    from morfeo_calib.pipeline.cluster import SchedulerLost, WorkerLost, _classify

    t = _task('{"elevation_deg":60.0}', 1)
    lost = _classify(t, KilledWorker("morfeo-x", "tcp://w:1", []))
    assert isinstance(lost, WorkerLost) and lost.exit_code == 5
    assert "died while building" in str(lost) and "\n" not in str(lost)
    for exc in (CommClosedError("in <TCP>: Stream is closed"), CancelledError(), TimeoutError()):
        gone = _classify(t, exc)
        assert isinstance(gone, SchedulerLost) and gone.exit_code == 2, exc
        assert str(gone).startswith("lost the dask scheduler while building")
    failed = _classify(t, ZeroDivisionError("float division by zero"))
    assert isinstance(failed, StageFailed) and failed.exit_code == 4
    own = StageFailed("stage 'reconstructor' failed at 60°: LinAlgError")
    assert _classify(t, own) is own
