"""The clusters a build can start: local worker processes, or SLURM jobs (dask-jobqueue).

Both declare each worker's memory as its ``MEMORY`` dask resource [bytes], the figure
:func:`morfeo_calib.pipeline.cluster.placements` places tasks by. dask-jobqueue is an
optional dependency (extra ``slurm``), imported only when a SLURM cluster is asked for.
Creating a :class:`dask_jobqueue.SLURMCluster` starts its scheduler here and submits
nothing; jobs are submitted by ``scale``.
"""

from __future__ import annotations

from typing import Any

from morfeo_calib.config.models import Slurm, SystemConfig
from morfeo_calib.errors import MorfeoError
from morfeo_calib.pipeline.cluster import MEMORY_RESOURCE

CLUSTERS = ("local", "slurm")


def slurm_config(cfg: SystemConfig) -> Slurm:
    """The configuration's ``compute.slurm`` section (exit 2 when absent)."""
    if cfg.compute.slurm is None:
        raise MorfeoError(
            "--cluster slurm needs a compute.slurm section in the configuration "
            "(queue, cores, memory_gib, walltime; account, processes, jobs optional)"
        )
    return cfg.compute.slurm


def slurm_kwargs(s: Slurm) -> dict[str, Any]:
    """Keyword arguments of :class:`dask_jobqueue.SLURMCluster` for ``s``: the job's
    cores, memory and walltime, each worker declaring its share of the memory."""
    per_worker = int(s.memory_gib * 2**30 / s.processes)
    kw: dict[str, Any] = {
        "queue": s.queue,
        "cores": s.cores,
        "processes": s.processes,
        "memory": f"{s.memory_gib:g}GiB",
        "walltime": s.walltime,
        "job_extra_directives": list(s.job_extra_directives),
        "job_script_prologue": list(s.job_script_prologue),
        "worker_extra_args": ["--resources", f"{MEMORY_RESOURCE}={per_worker}"],
    }
    if s.account is not None:
        kw["account"] = s.account
    if s.local_directory is not None:
        kw["local_directory"] = s.local_directory
    if s.interface is not None:
        kw["interface"] = s.interface
    return kw


def slurm_cluster(cfg: SystemConfig):
    """A :class:`dask_jobqueue.SLURMCluster` for ``compute.slurm`` (nothing submitted)."""
    s = slurm_config(cfg)
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        raise MorfeoError(
            "--cluster slurm needs dask-jobqueue: pip install 'morfeo-calib[slurm]'"
        ) from None
    return SLURMCluster(**slurm_kwargs(s))


def local_cluster(cfg: SystemConfig, n_workers: int, memory_bytes: float | None):
    """``n_workers`` local worker processes of ``compute.threads_per_worker`` threads,
    each declaring ``memory_bytes / n_workers`` (the build's memory budget) as its memory
    (``MEMORY`` resource and nanny ``memory_limit``)."""
    from distributed import LocalCluster

    kw: dict[str, Any] = {}
    if memory_bytes is not None:
        per = int(memory_bytes / n_workers)
        kw = {"memory_limit": per, "resources": {MEMORY_RESOURCE: per}}
    return LocalCluster(
        n_workers=n_workers,
        threads_per_worker=cfg.compute.threads_per_worker,
        processes=True,
        dashboard_address=None,
        **kw,
    )
