"""Executors start the workers of a study or sweep. A worker is `target(Worker)`: a picklable
function that opens the storage by URL and runs trials until there are none left (hpo.execution.workers),
so an executor only decides where those functions — or the objectives they call — run.

- `local`: one spawned process per worker on this machine (hpo.execution.pool.run_pool).
- `dask`: one driver thread per worker that holds the trials, their leases and the storage, and
  runs each trial's objective on a dask.distributed worker (hpo.execution.dask_executor): on the scheduler
  at `scheduler`, else on a LocalCluster started for the run.
"""
from __future__ import annotations

import functools
from typing import Callable, Protocol

from envs.errors import InputError
from hpo.execution import pool

EXECUTORS = ("local", "dask")


class StartWorkers(Protocol):
    def __call__(self, target: Callable[[pool.Worker], None], workers: int, *,
                 on_tick: Callable[[], None] | None = None) -> None: ...


def get_executor(name: str, scheduler: str | None = None) -> StartWorkers:
    """The executor `name`; `scheduler` (a dask scheduler address) only for dask."""
    if name not in EXECUTORS:
        raise InputError(f"--executor {name!r}: choose one of {', '.join(EXECUTORS)}")
    if name == "local":
        if scheduler is not None:
            raise InputError("--scheduler: only with --executor dask")
        return pool.run_pool
    try:
        import distributed  # noqa: F401  (only to refuse the executor where dask is missing)
    except ImportError as exc:
        raise InputError(f"--executor dask: dask.distributed is not installed ({exc}); "
                         "pip install 'dask[distributed]'") from None
    from hpo.execution import dask_executor
    return functools.partial(dask_executor.run_workers, scheduler=scheduler)
