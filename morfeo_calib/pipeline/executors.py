"""Where independent blocks run: in process, on dask's local threads, or on a cluster.

* ``serial``: a plain loop (tests, debugging);
* ``local`` (default): dask's threaded scheduler with ``compute.n_workers`` threads —
  the numerical kernels release the GIL, and nothing is pickled;
* ``distributed``: the blocks of a stage on an existing ``dask.distributed`` scheduler
  (``tcp://host:8786``); the block functions must then be picklable.

``build --scheduler`` / ``--cluster`` do not use the latter: they run whole condition
nodes as tasks on the workers (:mod:`morfeo_calib.pipeline.cluster`), each node's blocks
on its worker's threads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from morfeo_calib.errors import MorfeoError


class SchedulerError(MorfeoError):
    """The requested dask scheduler cannot be reached."""


@dataclass
class Executor:
    kind: str = "local"
    workers: int = 1
    address: str | None = None
    _client: Any = None

    def map(self, fn: Callable, items: list) -> list:
        if not items:
            return []
        if self.kind == "serial" or (self.kind == "local" and self.workers <= 1):
            return [fn(x) for x in items]
        if self.kind == "local":
            import dask

            tasks = [dask.delayed(fn, pure=False)(x) for x in items]
            return list(dask.compute(*tasks, scheduler="threads", num_workers=self.workers))
        client = self._connect()
        futures = client.map(fn, items, pure=False)
        return client.gather(futures)

    def _connect(self):
        if self._client is None:
            from distributed import Client

            try:
                self._client = Client(self.address, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SchedulerError(
                    f"cannot reach the dask scheduler at {self.address!r}: {exc}"
                ) from None
        return self._client

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None


def make_executor(scheduler: str | None = None, workers: int = 1, serial: bool = False) -> Executor:
    """Executor for ``--scheduler ADDRESS`` (distributed) or the local threaded default."""
    if serial:
        return Executor("serial", 1)
    if scheduler:
        return Executor("distributed", workers, scheduler)
    return Executor("local", max(1, workers))
