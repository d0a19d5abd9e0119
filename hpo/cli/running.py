"""How the commands that run workers report: log lines on stdout, one readable line (and the exit
code) for a worker stopped by a signal or a study halted by a code error."""
from __future__ import annotations

import logging
import signal
import sys
from typing import Callable


def log_setup() -> None:
    import optuna
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S", stream=sys.stdout)
    optuna.logging.set_verbosity(optuna.logging.WARNING)


def signal_exit_code(interrupted: BaseException) -> int:
    """128 + the signal's number, as a shell reports a process its signal ended (SIGTERM 143,
    SIGINT 130); Interrupted carries the signal's name."""
    try:
        return 128 + signal.Signals[str(interrupted)].value
    except KeyError:
        return 128 + signal.SIGINT.value


def serve(start: Callable, command: str, name: str) -> int:
    """Run a worker command's `start()`: 0 when nothing is left, 128 + N when stopped by signal N."""
    from hpo.execution import pool

    log_setup()
    try:
        result = start()
    except pool.Interrupted as exc:
        print(f"sec-hpo: worker stopped by {exc}: its running trial was failed and re-queued; any worker or "
              f"`sec-hpo {command} resume {name}` continues", file=sys.stderr)
        return signal_exit_code(exc)
    print(result.text())
    return 0


def run_guarded(start: Callable, name: str, storage_url: str | None, kind: str = "study", work: str = "trials") -> int:
    """Run `start()` (launch, resume, a sweep run); one readable line for a halted or interrupted
    run of `kind` (study | sweep), whose running `work` (trials | cells) were re-queued."""
    from hpo.execution import pool
    from hpo.studies import results

    log_setup()
    try:
        result = start()
    except pool.WorkerError as exc:
        halted = results.status(name, storage_url=storage_url).halted
        print(f"sec-hpo: error: {kind} {name} stopped: {halted or exc}; fix it, then "
              f"`sec-hpo {kind} resume {name}`", file=sys.stderr)
        return 1
    except pool.Interrupted as exc:
        print(f"sec-hpo: interrupted by {exc}: running {work} were failed and re-queued; continue with "
              f"`sec-hpo {kind} resume {name}`", file=sys.stderr)
        return signal_exit_code(exc)
    print(result.text())
    if getattr(result, "all_failed", lambda: False)():
        print(f"sec-hpo: error: {kind} {name}: every {work[:-1]} failed (see the log above); fix the cause, then "
              f"`sec-hpo {kind} resume {name}`", file=sys.stderr)
        return 1
    return 0
