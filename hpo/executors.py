"""Executors start the workers of a study or sweep. A worker is `target(Worker)`: a picklable
function that opens the storage by URL and runs trials until there are none left (hpo.workers),
so an executor only decides where those functions run.

- `local`: one spawned process per worker on this machine (hpo.workers.run_pool).
"""
from __future__ import annotations

from typing import Callable, Protocol, Sequence

from envs.errors import InputError
from hpo import workers


class StartWorkers(Protocol):
    def __call__(self, target: Callable[[workers.Worker], None], seeds: Sequence[int], *,
                 on_tick: Callable[[], None] | None = None) -> None: ...


EXECUTORS: dict[str, StartWorkers] = {"local": workers.run_pool}


def get_executor(name: str) -> StartWorkers:
    if name not in EXECUTORS:
        raise InputError(f"--executor {name!r}: choose one of {', '.join(EXECUTORS)}")
    return EXECUTORS[name]
