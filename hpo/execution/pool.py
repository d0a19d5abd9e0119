"""Worker processes: `run_pool` starts `workers` spawned processes (one torch/BLAS thread each)
that runs `target(Worker)` and waits for all of them; `StopSignals` turns SIGTERM/SIGINT into
`Interrupted` inside a trial. What a worker does with its process is the trial loop of
hpo.execution.workers; the dask executor (hpo.execution.dask_executor) runs the same targets in
threads with remote objectives.

A worker that stops on a code error exits with CODE_ERROR_EXIT; the pool then stops the others
(SIGTERM, then SIGKILL after STOP_WAIT_S).
"""
from __future__ import annotations

import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Callable, Iterator

import optuna

log = logging.getLogger(__name__)

CODE_ERROR_EXIT = 3
ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
STOP_WAIT_S = 60.0              # how long the pool waits for stopped workers before killing them


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived while a trial ran; optuna fails the trial like a KeyboardInterrupt."""


class WorkerError(RuntimeError):
    """A worker process stopped on a code error (its traceback went to stderr)."""



@dataclass(frozen=True)
class Worker:
    index: int
    # where objectives run when not in this thread: remote(objective, trial) -> value (hpo.execution.dask_executor)
    remote: Callable[[Callable[[optuna.Trial], float], optuna.Trial], float] | None = None
    signals: StopSignals | None = None      # this worker's stop requests (default: the process's signals)


class StopSignals:
    """SIGTERM/SIGINT handling of one process: the first signal raises Interrupted inside
    `interruptible()` (a running trial) and only sets `received` elsewhere; later ones are noted."""

    _installed: StopSignals | None = None

    def __init__(self) -> None:
        self.received: str | None = None
        self._armed = False

    @classmethod
    def install(cls) -> StopSignals:
        """The process's handlers (installed once; only the main thread can receive signals)."""
        if cls._installed is None:
            cls._installed = cls()
            if threading.current_thread() is threading.main_thread():
                for signum in (signal.SIGTERM, signal.SIGINT):
                    signal.signal(signum, cls._installed._handle)
        return cls._installed

    def _handle(self, signum: int, frame) -> None:
        first = self.received is None
        self.received = signal.Signals(signum).name
        if first and self._armed:
            self._armed = False
            raise Interrupted(self.received)

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        if self.received:
            raise Interrupted(self.received)
        self._armed = True
        try:
            yield
        finally:
            self._armed = False



def run_pool(target: Callable[[Worker], None], workers: int, *, name: str = "worker",
             on_tick: Callable[[], None] | None = None) -> None:
    """Run `target(Worker(i))` in `workers` spawned processes, i = 0 .. workers - 1, until all have exited.

    `target` must be picklable (a module-level function or a functools.partial of one).
    Raises WorkerError when a worker stopped on a code error (the others are stopped first) and
    Interrupted when this process got SIGTERM/SIGINT (forwarded to the workers, which end their
    trials as failed). A worker killed by a signal (SIGKILL, OOM) is logged; its trial is stale
    and the next reap re-queues it.
    """
    context = multiprocessing.get_context("spawn")
    with _environment(ONE_THREAD_ENV):
        processes = [context.Process(target=_worker_main, args=(target, Worker(i)), name=f"{name}-{i}")
                     for i in range(workers)]
        for process in processes:
            process.start()
    stop: list[str] = []

    def forward(signum: int, frame) -> None:
        stop.append(signal.Signals(signum).name)
        _terminate(processes)

    previous = {signum: signal.signal(signum, forward) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        _wait(processes, on_tick)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if stop:
        raise Interrupted(stop[0])
    errors = [f"{process.name} (exit code {process.exitcode})" for process in processes if process.exitcode > 0]
    if errors:
        raise WorkerError(f"{', '.join(errors)} stopped on an error (traceback above)")


def _wait(processes: list[multiprocessing.Process], on_tick: Callable[[], None] | None = None) -> None:
    """Wait for every process, calling `on_tick()` about once a second; after the first error exit,
    stop the rest (and kill after STOP_WAIT_S)."""
    stopping_since: float | None = None
    running = set(processes)
    while running:
        multiprocessing.connection.wait([p.sentinel for p in running], timeout=1.0)
        if on_tick is not None:
            on_tick()
        for process in [p for p in running if not p.is_alive()]:
            running.discard(process)
            if process.exitcode < 0:
                log.warning("%s (pid %d) was killed by %s; a trial it held will be re-queued", process.name,
                            process.pid, signal.Signals(-process.exitcode).name)
        if stopping_since is None and any(p.exitcode is not None and p.exitcode > 0 for p in processes):
            stopping_since = time.monotonic()
            _terminate(processes)
        if stopping_since is not None and time.monotonic() - stopping_since > STOP_WAIT_S:
            for process in running:
                process.kill()
    for process in processes:
        process.join()


def _terminate(processes: list[multiprocessing.Process]) -> None:
    for process in processes:
        if process.is_alive():
            process.terminate()


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables while the children are spawned (they inherit them)."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


ORPHAN_GRACE_S = 60.0     # how long an orphaned worker may take to fail its trial before it exits hard


def _exit_with_parent() -> None:
    """Stop this worker when the process that started it dies (`kill -9` of `sweep run`): a SIGTERM
    to itself fails and re-queues its running trial as any stop does, so it takes no new one; if
    that has not ended the process within ORPHAN_GRACE_S, it exits hard (its trial is then stale)."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()
        log.warning("the parent process (pid %s) is gone: stopping", parent.pid)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(ORPHAN_GRACE_S)
        os._exit(CODE_ERROR_EXIT)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_main(target: Callable[[Worker], None], worker: Worker) -> None:
    signals = StopSignals.install()
    _exit_with_parent()
    sys.stdout.reconfigure(line_buffering=True)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s w{worker.index} %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stdout)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    try:
        target(worker)
    except Interrupted:
        pass
    except Exception:
        traceback.print_exc()
        sys.stderr.flush()
        sys.exit(CODE_ERROR_EXIT)
    if signals.received:
        log.info("stopped by %s", signals.received)
