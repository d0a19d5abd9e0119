"""Launching and resuming studies: the study row and its stored definition, then worker
processes that run trials to the budget (hpo.execution.workers), with stale trials reaped (hpo.execution.lease).

The budget and worker count given on the command line (`--trials`, `--workers`) are part of the
study: they are stored with it and a later `resume` keeps them unless given new ones. A value the
command line never set follows the definition file.
"""
from __future__ import annotations

import functools
import itertools
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable

import optuna

from envs.errors import InputError
from hpo.common.provenance import provenance
from hpo.execution import lease, pool, storage, workers
from hpo.execution.executors import get_executor
from hpo.studies.definition import StudyDefinition, load_definition
from hpo.studies.fingerprint import describe_changes, fingerprint, fingerprint_parts
from hpo.studies.results import status
from hpo.studies.store import OVERRIDES_ATTR, open_study, store_definition

log = logging.getLogger(__name__)

WORKER_MEMORY_MB = 190             # resident size of one worker process (torch, SB3, the envs; issue 14)
PROGRESS_POLL_S = 5.0              # how often the launching process counts finished trials
PROGRESS_LINES = 10                # about this many progress lines per launch


class Progress:
    """The launching process's progress lines: one per `every` finished trials, with the time
    left at the pace of this launch so far. Plain log lines (no carriage returns), so a log file
    or CI output stays readable."""

    def __init__(self, study: optuna.Study, budget: int) -> None:
        self.study, self.budget = study, budget
        self.started, self.polled = time.monotonic(), 0.0
        self.first = workers.finished_count(study)
        self.every = max(1, (budget - self.first) // PROGRESS_LINES)
        self.next = self.first + self.every

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self.polled < PROGRESS_POLL_S:
            return
        self.polled = now
        finished = workers.finished_count(self.study)
        if finished < self.next or finished >= self.budget:
            return
        left_s = (now - self.started) / (finished - self.first) * (self.budget - finished)
        log.info("study %s: %d/%d finished, about %s left", self.study.study_name, finished, self.budget,
                 _duration(left_s))
        self.next = finished + self.every


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _start_line(study: optuna.Study, definition: StudyDefinition) -> None:
    finished = workers.finished_count(study)
    log.info("study %s: %d trials to run (%d/%d finished) on %d worker process%s", study.study_name,
             max(0, definition.trials - finished), finished, definition.trials, definition.workers,
             "" if definition.workers == 1 else "es")
    cores = os.cpu_count() or 1
    if definition.workers > cores:
        log.warning("study %s: %d workers on %d CPU cores; each worker is a process of about %d MB "
                    "(%.1f GB in all) and they share the cores", study.study_name, definition.workers, cores,
                    WORKER_MEMORY_MB, definition.workers * WORKER_MEMORY_MB / 1000)


def _study_worker(url: str, name: str, device: str, worker: pool.Worker,
                  definition: StudyDefinition | None = None) -> None:
    """What each worker process runs: this study's trials (sampled per trial, hpo.studies.samplers), training on
    the torch `device`. The stored definition is parsed here, once per process, unless the caller
    (a worker command in its own process) passes the one it has parsed."""
    import warnings
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    study, definition = open_study(url, name, sampler=True, definition=definition)
    workers.run_trials(worker, study, definition.problem.objective(definition, device), budget=definition.trials,
                           policy=definition.lease, trial_seed=definition.trial_seed,
                           queued_only=definition.problem.queued_only)


def run(url: str, name: str, *, executor: str = "local", scheduler: str | None = None,
        on_tick: Callable[[], None] | None = None, device: str = "cpu",
        definition: StudyDefinition | None = None) -> None:
    """Run the stored definition of study `name` (`definition`: the one the caller has just
    stored) to its budget in worker processes started by `executor` (hpo.execution.executors;
    `scheduler`: a dask scheduler's address), training on the torch `device`; `on_tick()` is
    called about once a second meanwhile (progress).

    A pool ends short of the budget when a worker was killed after the others had stopped
    taking trials; its re-queued trial then gets a new pool, as long as pools make progress.
    """
    start_workers = get_executor(executor, scheduler)
    study, definition = open_study(url, name, definition=definition)
    queued_only = definition.problem.queued_only
    launch_number = int(study.user_attrs.get("launches", 0)) + 1
    study.set_user_attr("launches", launch_number)
    study.set_user_attr(workers.HALTED_ATTR, None)
    lease.reap_stale(study, definition.lease)
    _start_line(study, definition)
    # a caller with its own progress report (sweeps) replaces the progress lines
    on_tick = on_tick or Progress(study, definition.trials)
    progress = -1
    for _ in itertools.count():
        finished = workers.finished_count(study)
        if finished == progress or not workers.wants_work(study, definition.trials, queued_only=queued_only):
            return      # done, or the last pool finished nothing: what is left waits for `resume`
        progress = finished
        try:
            start_workers(functools.partial(_study_worker, url, name, device), definition.workers, on_tick=on_tick)
        finally:
            # every local worker has exited: their unfinished trials are stale now, not RUNNING
            lease.reap_stale(study, definition.lease)


def _given(trials: int | None, workers: int | None) -> dict[str, int]:
    return {key: value for key, value in (("trials", trials), ("workers", workers)) if value is not None}


def launch(path: str | Path, *, name: str | None = None, storage_url: str | None = None,
           trials: int | None = None, workers: int | None = None, enqueue_paper: bool = False,
           executor: str = "local", scheduler: str | None = None, create_only: bool = False, device: str = "cpu"):
    """Create the study of definition file `path` (name: the file's stem) and run it to its budget
    (`create_only`: only create it; worker commands or `resume` run it)."""
    overrides = _given(trials, workers)
    definition = load_definition(path).with_overrides(**overrides)
    if definition.problem.launch_hint:
        raise InputError(f"{path}: method {definition.method}: {definition.problem.launch_hint}")
    name = storage.check_study_name(name if name is not None else Path(path).stem)
    params = definition.problem.paper_params(definition) if enqueue_paper else None
    url = storage.resolve_url(storage_url)
    storage.check_writable(url)
    get_executor(executor, scheduler)       # a bad --executor is refused before the study is made
    study = storage.create_study(storage.open_storage(url, create=True), name, definition.directions)
    store_definition(study, definition, str(Path(path).resolve()), overrides)
    if params is not None:
        study.enqueue_trial(params, user_attrs={"source": "paper"})
    if not create_only:
        run(url, name, executor=executor, scheduler=scheduler, device=device, definition=definition)
    return status(name, storage_url=url, definition=definition)


def resume(name: str, *, storage_url: str | None = None, trials: int | None = None, workers: int | None = None,
           definition_path: str | Path | None = None, force: bool = False, executor: str = "local",
           scheduler: str | None = None, device: str = "cpu"):
    """Continue a study: reap its stale trials, then run to its budget (`trials` changes it).

    The definition is re-read from `definition_path`, else from the file the study was launched
    from if it still exists, else the stored copy is used; budget and workers set on an earlier
    command line stay unless given again. A definition whose fingerprint differs from the study's
    is refused unless `force` (then it is adopted).
    """
    get_executor(executor, scheduler)
    url = storage.resolve_url(storage_url)
    study, stored = open_study(url, name)
    source = str(Path(definition_path).resolve()) if definition_path is not None else study.user_attrs.get("source")
    read_file = definition_path is not None or (source is not None and Path(source).is_file())
    overrides = {**study.user_attrs.get(OVERRIDES_ATTR, {}), **_given(trials, workers)}
    definition = (load_definition(source) if read_file else stored).with_overrides(**overrides)
    for what in ("benchmark", "method"):
        # not even with --force: the study's trials would mix two problems (PI trials and agent trials)
        if getattr(definition, what) != getattr(stored, what):
            raise InputError(f"study {name!r}: {source if read_file else 'its definition'} has {what} "
                             f"{getattr(definition, what)}, the study {getattr(stored, what)}; a study keeps its "
                             f"{what}: launch a new study with --name")
    if fingerprint(definition) != study.user_attrs.get("fingerprint"):
        changes = describe_changes(study.user_attrs.get("fingerprint_parts", {}), fingerprint_parts(definition))
        if not force:
            raise InputError(f"study {name!r}: {source if read_file else 'its definition'} changed since launch: "
                             f"{changes or 'schema'}; "
                             f"restore it, launch a new study with --name, or pass --force to adopt it")
        log.warning("study %s adopts the changed definition (%s)", name, changes)
    _warn_provenance(name, study.user_attrs.get("provenance", {}))
    store_definition(study, definition, source, overrides)
    run(url, name, executor=executor, scheduler=scheduler, device=device, definition=definition)
    return status(name, storage_url=url, definition=definition)


def serve(url: str, name: str, *, index: int = 0, device: str = "cpu",
          definition: StudyDefinition | None = None) -> None:
    """Run trials of study `name` in this process until none are left (`study worker`, `sweep
    worker`: any node may start one at any time). SIGTERM/SIGINT end the running trial as failed
    and re-queued, then raise hpo.execution.pool.Interrupted. `definition`: the study's stored one,
    where the caller has parsed it already."""
    if definition is None:
        _, definition = open_study(url, name)   # refuses a missing study or one without a definition
    signals = pool.StopSignals.install()
    log.info("worker %d on study %s", index, name)
    _study_worker(url, name, device, pool.Worker(index, signals=signals), definition)
    if signals.received:
        raise pool.Interrupted(signals.received)


def _warn_provenance(name: str, launched: dict[str, Any]) -> None:
    now = provenance()
    changed = [key for key, value in now["versions"].items() if launched.get("versions", {}).get(key) != value]
    if changed:
        log.warning("study %s: package versions changed since launch: %s", name, ", ".join(changed))
    if launched.get("git_revision") not in (None, now["git_revision"]):
        log.warning("study %s: code revision %s differs from launch (%s)", name, now["git_revision"][:12],
                    str(launched["git_revision"])[:12])
