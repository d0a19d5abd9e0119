"""Leases on running trials: who holds a trial, whether that holder still lives, and re-queueing
the work of a holder that died. Works on every optuna RDB storage (SQLite, PostgreSQL), any host.

A RUNNING trial is stale when
- its holder ran on this machine (same host name, boot and PID namespace) and that process is
  gone: a dead local PID counts at once, with no grace period (a reused PID is told apart by the
  process start time). A live local holder is never stale, whatever its heartbeat says (after a
  suspend every heartbeat is old);
- its holder ran elsewhere and its heartbeat (optuna's, written every `heartbeat_s`) is older
  than `grace_s`; or
- it has no holder recorded and started more than `grace_s` ago (its worker died between taking
  the trial and recording itself; a worker that runs out of other work waits for such a trial
  rather than end with it RUNNING, hpo.execution.workers.run_trials).
A stale trial is failed and re-queued as a WAITING trial with the same parameters and user
attrs (its seed included), at most `max_retries` times per original trial.
"""
from __future__ import annotations

import contextlib
import datetime
import functools
import logging
import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import optuna
from optuna.trial import FrozenTrial, TrialState

from hpo.execution import storage

log = logging.getLogger(__name__)

# user attrs a holder writes while it runs a trial; a retry starts without them
HOLDER_ATTRS = ("worker", "host", "pid", "process_key")
BATCH_ATTR = "batch"            # the numbers of the trials run as one batch with it (hpo.execution.workers.run_batch)
RUN_ATTRS = (*HOLDER_ATTRS, "fail_reason", "prune_reason", "objective_s", BATCH_ATTR,
             "population")   # the last: how full its population was (hpo.studies.population_objective)
# Optuna's own retry attributes (RetryHeartbeatStaleTrialCallback.retried_trial_number / retry_history
# read them): the original trial's number and the numbers of the trials this one retries, oldest first
FAILED_TRIAL = "failed_trial"
RETRY_HISTORY = "retry_history"
GIVEN_BACK = "given_back"          # user attr of a new trial failed unrun because the budget was full


@dataclass(frozen=True)
class LeasePolicy:
    heartbeat_s: int = 10      # the holder records a heartbeat this often
    grace_s: int = 60          # a heartbeat older than this makes the trial stale
    max_retries: int = 3       # re-queues per original trial (a trial that kills its worker stops here)

    @property
    def expired_reason(self) -> str:
        return f"no heartbeat for {self.grace_s} s"

    def storage_options(self) -> dict[str, Any]:
        """Keyword arguments of hpo.execution.storage.open_storage for optuna's heartbeat table and its
        expiry query (which `stale_trials` reads; `heartbeat` writes it)."""
        return {"heartbeat_s": self.heartbeat_s, "grace_s": self.grace_s}


@dataclass(frozen=True)
class Holder:
    """The process that runs a trial, as recorded in the trial's user attrs."""

    worker: int
    host: str
    pid: int
    process_key: str      # "<boot id>/<PID namespace>/<start time>"; "" where /proc is absent

    @classmethod
    def current(cls, worker: int) -> Holder:
        pid = os.getpid()
        return cls(worker, socket.gethostname(), pid, _process_key(pid))

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> Holder | None:
        if not all(key in attrs for key in HOLDER_ATTRS):
            return None
        return cls(int(attrs["worker"]), str(attrs["host"]), int(attrs["pid"]), str(attrs["process_key"]))

    def attrs(self) -> dict[str, Any]:
        return {"worker": self.worker, "host": self.host, "pid": self.pid, "process_key": self.process_key}

    def is_local(self) -> bool:
        """Whether this machine can see the holder's process (same host, boot and PID namespace)."""
        machine = self.process_key.rpartition("/")[0]
        return self.host == socket.gethostname() and machine == _machine_key()

    def is_alive(self) -> bool:
        """For a local holder: its process exists, is not a zombie and is the one that took the trial."""
        if _HAS_PROC and Path(f"/proc/{self.pid}").exists():
            return _process_key(self.pid) == self.process_key
        # no /proc, or the process is hidden from us (hidepid) or gone
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


_HAS_PROC = Path("/proc/self/stat").exists()


@functools.cache
def _machine_key() -> str:
    if not _HAS_PROC:
        return ""
    boot_id = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    return f"{boot_id}/{os.readlink('/proc/self/ns/pid')}"


def _process_key(pid: int) -> str:
    """Machine key plus the start time of process `pid`; "" if it does not exist or is a zombie."""
    if not _HAS_PROC:
        return ""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return ""
    # fields after the command name (which may hold spaces and parentheses): state is field 3,
    # the start time (clock ticks since boot) field 22
    fields = stat.rpartition(")")[2].split()
    if fields[0] in ("Z", "X"):
        return ""
    return f"{_machine_key()}/{fields[19]}"


@contextlib.contextmanager
def heartbeat(study: optuna.Study, trial: optuna.Trial, interval_s: int) -> Iterator[None]:
    """Record `trial`'s heartbeat at once and then every `interval_s` while the body runs.

    optuna's own heartbeat comes with Study.optimize, which also fails heartbeat-stale trials by
    the heartbeat alone; the workers use ask/tell so that the rules above decide.
    """
    stop = threading.Event()

    def beat() -> None:
        while True:
            try:
                storage.record_heartbeat(study, trial)
            except Exception as exc:       # a missed beat is not fatal; a run of them makes the trial stale
                log.warning("trial %d: heartbeat not recorded (%s)", trial.number, exc)
            if stop.wait(interval_s):
                return

    thread = threading.Thread(target=beat, name=f"heartbeat-{trial.number}", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def stale_trials(study: optuna.Study, policy: LeasePolicy) -> list[tuple[FrozenTrial, str]]:
    """The study's stale trials with the reason for each; reads only."""
    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    if not running:
        return []
    expired = storage.expired_trials(study)
    now = datetime.datetime.now()
    stale = []
    for trial in running:
        holder = Holder.from_attrs(trial.user_attrs)
        if holder is not None and holder.is_local():
            if not holder.is_alive():
                stale.append((trial, f"worker {holder.worker} (pid {holder.pid} on {holder.host}) is gone"))
        elif trial.number in expired:
            stale.append((trial, policy.expired_reason))
        elif holder is None and trial.datetime_start and \
                (now - trial.datetime_start).total_seconds() > policy.grace_s:
            stale.append((trial, "no holder recorded"))
    return stale


def untaken_wait(study: optuna.Study, policy: LeasePolicy) -> float | None:
    """Seconds until every RUNNING trial without a recorded holder is either taken (its holder
    records itself within moments) or stale (started more than `grace_s` ago); None when there
    is no such trial. A worker killed between taking a trial and recording itself leaves one."""
    now = datetime.datetime.now()
    waits = [policy.grace_s - (now - trial.datetime_start).total_seconds()
             for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
             if Holder.from_attrs(trial.user_attrs) is None and trial.datetime_start]
    return max(0.0, max(waits)) if waits else None


def reap_stale(study: optuna.Study, policy: LeasePolicy) -> list[int]:
    """Fail and re-queue every stale trial; returns the numbers of the trials this call failed.

    Several processes may reap at once: the one whose state change wins re-queues.
    """
    reaped = []
    for trial, reason in stale_trials(study, policy):
        if mark_failed(study, trial, reason):
            reaped.append(trial.number)
            requeue(study, trial, policy=policy, reason=reason)
    return reaped


def mark_failed(study: optuna.Study, trial: FrozenTrial, reason: str) -> bool:
    """Fail a RUNNING trial some other process holds; False if another process finished it first."""
    return storage.fail_trial(study, trial, {"fail_reason": reason})


def was_queued(study: optuna.Study, trial: optuna.Trial) -> bool:
    """Whether `trial` came from the queue (an enqueued trial or a retry) rather than the sampler."""
    attrs = storage.frozen_trial(study, trial).system_attrs
    return "fixed_params" in attrs or FAILED_TRIAL in attrs


def give_back(study: optuna.Study, trial: optuna.Trial) -> None:
    """Fail a new trial that this process holds and has not run: the budget was full (not re-queued)."""
    storage.fail_trial(study, trial, {"fail_reason": "budget reached while the trial was created; not run",
                                      GIVEN_BACK: True})


def requeue(study: optuna.Study, trial: FrozenTrial, *, policy: LeasePolicy, reason: str) -> int | None:
    """Queue a WAITING copy of a failed `trial`: same params, distributions and user attrs (seed
    included), without what its run recorded. Returns the new trial's number, or None at the cap."""
    history = [*trial.system_attrs.get(RETRY_HISTORY, []), trial.number]
    if len(history) > policy.max_retries:
        log.warning("trial %d (%s) is not retried: trial %d has failed %d times (max_retries %d)",
                    trial.number, reason, history[0], len(history), policy.max_retries)
        return None
    user_attrs = {key: value for key, value in trial.user_attrs.items() if key not in RUN_ATTRS}
    retry = optuna.trial.create_trial(
        state=TrialState.WAITING, params=trial.params, distributions=trial.distributions,
        user_attrs={**user_attrs, "retry_reason": reason},
        system_attrs={**trial.system_attrs, FAILED_TRIAL: history[0], RETRY_HISTORY: history})
    number = storage.add_trial(study, retry)
    log.warning("trial %d failed (%s); re-queued as trial %d with the same parameters", trial.number, reason, number)
    return number


def retried_from(trial: FrozenTrial) -> int | None:
    """The number of the original trial that `trial` retries, None for an original."""
    history = trial.system_attrs.get(RETRY_HISTORY)
    return history[0] if history else None
