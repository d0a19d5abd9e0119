"""The dask executor: trials' objectives run on dask.distributed workers, storage stays with the driver.

Design. The driver (the process that runs `sweep run/resume` or `study launch/resume`) runs one
thread per worker slot, and each thread runs the ordinary trial loop (hpo.execution.workers.run_trials):
it asks for the trial, records itself as its holder, keeps its heartbeat and tells the outcome.
Only the objective — the pure unit of work: train and score one sweep cell, or one study trial —
is submitted to dask, where it runs against a `TrialProxy`. Every call the objective makes on its
trial (`suggest_*`, `report`, `should_prune`, `set_user_attr`, reading `user_attrs`) travels over a
dask Queue to the driver's thread, which makes it on the real trial and sends the answer back. So

- dask workers never open the storage: a laptop's SQLite file can drive a cluster's workers;
- pruning works as in a local worker (the driver answers `should_prune` from the storage);
- a dask worker that dies mid-trial loses nothing: the scheduler runs the objective again on
  another worker (a new attempt, told apart from the dead one's late messages); after
  `distributed.scheduler.allowed-failures` deaths it gives up (KilledWorker) and the driver fails
  and re-queues the trial (hpo.execution.workers.WorkLost). A killed driver leaves RUNNING trials whose
  holder is its dead PID, which the next `resume` reaps (hpo.execution.lease).

Without a scheduler address a `distributed.LocalCluster` of one single-threaded worker process per
slot is started (and stopped) on this machine.
"""
from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
import traceback
import uuid
from typing import Any, Callable

from hpo.execution import pool, workers

log = logging.getLogger(__name__)

# Queues are polled (get(batch=True) returns at once): a blocking get with a timeout makes the
# scheduler log a traceback at every timeout
POLL_S = 0.02
IDLE_POLL_S = 0.2            # the driver's longest wait between polls while no call arrives
ATTRIBUTES = ("user_attrs", "params", "distributions", "system_attrs", "datetime_start")
WORKER_ATTRS = ("dask_worker", "dask_host", "dask_pid")    # user attrs: where the objective ran last


class Cancelled(Exception):
    """The driver gave the trial up (a stop signal) while its objective still ran on a worker."""


class TrialProxy:
    """The `optuna.Trial` an objective sees on a dask worker; each call is made in the driver."""

    def __init__(self, channel: str, number: int):
        from distributed import Event, Queue

        self.number = number
        self._attempt = uuid.uuid4().hex
        self._requests = Queue(f"{channel}-requests")
        self._replies = Queue(f"{channel}-{self._attempt}")
        self._cancelled = Event(f"{channel}-cancelled")

    def _call(self, name: str, args: tuple | None, kwargs: dict | None) -> Any:
        self._requests.put((self._attempt, name, args, kwargs))
        polls = 0
        while not (replies := self._replies.get(batch=True)):
            polls += 1
            if polls % 50 == 0 and self._cancelled.is_set():
                raise Cancelled(f"trial {self.number}")
            time.sleep(POLL_S)
        status, value = replies[0]
        if status == "error":
            raise value
        return value

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        if name in ATTRIBUTES:
            return self._call(name, None, None)
        return lambda *args, **kwargs: self._call(name, args, kwargs)


def _run_objective(objective: Callable[[Any], float], channel: str, number: int) -> float:
    """What a dask worker runs: the objective on a proxy of trial `number`."""
    from distributed import get_worker

    trial = TrialProxy(channel, number)
    for key, value in zip(WORKER_ATTRS, (get_worker().address, socket.gethostname(), os.getpid())):
        trial.set_user_attr(key, value)
    try:
        return objective(trial)
    finally:
        trial._replies.close()


class DaskObjective:
    """`objective(trial)` for a driver thread: submit the objective to dask, answer its proxy's calls."""

    def __init__(self, client, signals: pool.StopSignals):
        self.client, self.signals = client, signals

    def __call__(self, objective: Callable[[Any], float], trial) -> float:
        from distributed import Event, Queue
        from distributed.scheduler import KilledWorker

        channel = f"sec-hpo-{uuid.uuid4().hex}"
        requests, cancelled = Queue(f"{channel}-requests", client=self.client), Event(f"{channel}-cancelled",
                                                                                       client=self.client)
        idle = POLL_S
        future = self.client.submit(_run_objective, objective, channel, trial.number, pure=False,
                                    key=f"trial-{trial.number}-{channel}")
        try:
            while True:
                if self.signals.received:
                    cancelled.set()
                    future.cancel()
                    raise pool.Interrupted(self.signals.received)
                # done is read before the queue: a finished objective's last request is then in it
                done = future.done()
                calls = requests.get(batch=True)
                for attempt, name, args, kwargs in calls:
                    try:
                        value = getattr(trial, name)
                        reply = ("ok", value if args is None else value(*args, **kwargs))
                    except Exception as exc:     # e.g. a bad suggest: the objective sees it as a local one would
                        reply = ("error", exc)
                    Queue(f"{channel}-{attempt}", client=self.client).put(reply)
                if done:
                    break
                # back off while the objective computes: each poll is a message to the scheduler
                idle = POLL_S if calls else min(2 * idle, IDLE_POLL_S)
                time.sleep(idle)
            try:
                return future.result()
            except KilledWorker as exc:
                raise workers.WorkLost(f"dask gave trial {trial.number} up after its workers died: {exc}") from None
        finally:
            requests.close()


def run_workers(target: Callable[[pool.Worker], None], workers: int, *,
                on_tick: Callable[[], None] | None = None, scheduler: str | None = None) -> None:
    """Run `target(Worker(i))` in `workers` driver threads, objectives on dask (module docstring): on
    the scheduler at `scheduler`, else on a LocalCluster of `workers` processes.

    Raises hpo.execution.pool.Interrupted on SIGTERM/SIGINT (every running trial failed and re-queued) and
    hpo.execution.pool.WorkerError when a thread stopped on a code error (the others are stopped first).
    """
    from distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, env=pool.ONE_THREAD_ENV,
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        else:
            client = stack.enter_context(Client(scheduler))
        signals = [pool.StopSignals() for _ in range(workers)]
        errors: list[str] = []

        def stop(reason: str) -> None:
            for s in signals:
                s.received = s.received or reason

        def work(index: int) -> None:
            worker = pool.Worker(index, remote=DaskObjective(client, signals[index]), signals=signals[index])
            try:
                target(worker)
            except pool.Interrupted:
                pass
            except Exception:
                traceback.print_exc()
                errors.append(f"driver thread {index}")
                stop("another worker's code error")

        threads = [threading.Thread(target=work, args=(i,), name=f"dask-{i}") for i in range(workers)]
        received: list[str] = []

        def forward(signum: int, frame) -> None:
            received.append(signal.Signals(signum).name)
            stop(received[0])

        in_main = threading.current_thread() is threading.main_thread()
        previous = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)} if in_main else {}
        try:
            for thread in threads:
                thread.start()
            while alive := [thread for thread in threads if thread.is_alive()]:
                alive[0].join(1.0)
                if on_tick is not None:
                    on_tick()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
    if received:
        raise pool.Interrupted(received[0])
    if errors:
        raise pool.WorkerError(f"{', '.join(errors)} stopped on an error (traceback above)")
