"""The trial loop of a worker (hpo.execution.pool starts the processes that run it).

`run_trials` is the loop a worker's target runs over the
trials of an Optuna study: it takes waiting trials (retries, enqueued ones) first, new ones while
the budget of finished trials allows, records who runs each trial (hpo.execution.lease.Holder) and its seed,
and reaps stale trials before each one. The storage URL is all a worker needs, so the same target
runs on other machines (`study worker`, `sweep worker`); a Worker with `remote` set runs the loop
here and each objective elsewhere (the dask executor, hpo.execution.dask_executor). A BatchObjective (sweep
cells trained as one batch) takes several queued trials at once (`claim_batch`), each with its own
lease, and runs them in this process (`run_batch`, which also runs the single trials).

Signals: the first SIGTERM or SIGINT ends the current trial as failed (re-queued with the same
parameters) and the worker exits cleanly; outside a trial it only stops the loop.
A code error (any exception the objective lets through) fails the trial, halts the study for every
worker (`halted` study attr) and exits the worker with CODE_ERROR_EXIT; the pool then stops the others.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import time
import warnings
from typing import Callable, Hashable

import optuna
from optuna.trial import FrozenTrial, TrialState

from hpo.execution import lease, storage
from hpo.execution.pool import StopSignals, Worker

log = logging.getLogger(__name__)

FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
HALTED_ATTR = "halted"          # study user attr: why the study stopped on a code error (None when not)
BATCH_ATTR = lease.BATCH_ATTR   # trial user attr: the numbers of the trials run as one batch with it


class WorkLost(RuntimeError):
    """The process that ran a trial's objective elsewhere died (e.g. a dask worker, too often):
    the trial is failed and re-queued, the study goes on."""



def trial_counts(study: optuna.Study) -> dict[TrialState, int]:
    counts = {state: 0 for state in TrialState}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state] += 1
    return counts


def finished_count(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=FINISHED))


def wants_work(study: optuna.Study, budget: int, *, queued_only: bool = False) -> bool:
    """Queued trials always run; a new one only while finished + running trials stay under budget
    (and never where `queued_only`: sweeps run their enqueued cells and nothing else)."""
    counts = trial_counts(study)
    if counts[TrialState.WAITING]:
        return True
    return not queued_only and sum(counts[state] for state in FINISHED) + counts[TrialState.RUNNING] < budget


def over_budget(study: optuna.Study, trial: optuna.Trial, budget: int) -> bool:
    """Whether the new `trial` (asked after `wants_work` said yes) exceeds the budget after all.

    Several workers may pass `wants_work` at the same moment. The running trials then share the
    slots left (budget - finished) in the order of their numbers, so exactly the trials beyond the
    budget give themselves back, whichever process looks first.
    """
    trials = study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING))
    slots = budget - sum(t.state in FINISHED for t in trials)
    running = sorted(t.number for t in trials if t.state == TrialState.RUNNING)
    return trial.number not in running[:max(slots, 0)]


class BatchObjective:
    """An objective over several queued trials at once (sweep cells trained as one batch).

    `group(trial)` says which queued trials may share a batch, `batch_size` how many at most;
    `objective(trials)` returns each trial's value (NaN: that trial failed; an optuna.TrialPruned:
    that trial was pruned). What it raises ends every trial of the batch alike (run_batch).
    """

    batch_size: int = 1
    asks_new: bool = False      # True: a batch also takes new trials from the sampler (claim_population)

    def group(self, trial: FrozenTrial) -> Hashable:
        raise NotImplementedError

    def __call__(self, trials: list[optuna.Trial]) -> list[float]:
        raise NotImplementedError


def claim_batch(study: optuna.Study, objective: BatchObjective, holder: lease.Holder) -> list[optuna.Trial]:
    """Up to `batch_size` queued trials of one group: the group of the oldest queued trial, oldest
    first. Each is claimed as Study.ask claims a queued trial, so no other process gets it, and
    records `holder` at once (record_holder); [] where other processes took them all first."""
    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    if not waiting:
        return []
    group = objective.group(waiting[0])
    claimed = []
    for frozen in waiting:
        if len(claimed) == objective.batch_size:
            break
        if objective.group(frozen) == group:
            trial = storage.claim_waiting_trial(study, frozen)
            if trial is not None:
                record_holder(trial, holder)
                claimed.append(trial)
    return claimed


def claim_population(study: optuna.Study, objective: BatchObjective, holder: lease.Holder, budget: int,
                     queued_only: bool) -> list[optuna.Trial]:
    """Up to `batch_size` trials for one population (an objective that asks new trials): the queued
    ones first (claim_batch), then new ones from the sampler while the budget allows; a new one
    that turns out to exceed it (another worker took the slot meanwhile) is given back."""
    trials = claim_batch(study, objective, holder)
    while len(trials) < objective.batch_size and not queued_only and wants_work(study, budget):
        trial = _ask(study)
        record_holder(trial, holder)
        if not lease.was_queued(study, trial) and over_budget(study, trial, budget):
            lease.give_back(study, trial)
            break
        trials.append(trial)
    return trials


def _ask(study: optuna.Study) -> optuna.Trial:
    with warnings.catch_warnings():
        # optuna's note that its heartbeat expects Study.optimize: hpo.execution.lease beats here instead
        warnings.simplefilter("ignore", UserWarning)
        return study.ask()


def record_holder(trial: optuna.Trial, holder: lease.Holder) -> None:
    """Record who runs `trial`, first thing after taking it: until then a dead worker's trial
    looks like one still being taken, stale only after lease.grace_s (hpo.execution.lease); a worker
    that runs out of work waits that long for such trials (run_trials, lease.untaken_wait)."""
    for key, value in holder.attrs().items():
        trial.set_user_attr(key, value)


def run_trials(worker: Worker, study: optuna.Study, objective: Callable[[optuna.Trial], float] | BatchObjective,
               *, budget: int, policy: lease.LeasePolicy, trial_seed: Callable[[int], int],
               signals: StopSignals | None = None, queued_only: bool = False) -> None:
    """Run trials of `study` until `budget` trials have finished, the study is halted or a stop
    signal arrives (`signals`: default the process's SIGTERM/SIGINT handlers).
    A trial without a `seed` user attr gets `trial_seed(trial.number)`. A new trial that turns out
    to exceed the budget (another worker took the last slot at the same moment) is given back:
    failed with `given_back` set, before it ran anything. A BatchObjective takes queued trials
    only, a batch at a time (claim_batch), in this process; one that asks new trials (a
    population) takes queued and new ones (claim_population)."""
    signals = signals or worker.signals or StopSignals.install()
    batched = isinstance(objective, BatchObjective)
    if worker.remote is not None:
        if batched:
            raise ValueError("a batch objective runs in its worker's process, not remotely")
        objective = functools.partial(worker.remote, objective)
    holder = lease.Holder.current(worker.index)
    asks = batched and objective.asks_new
    while not signals.received:
        lease.reap_stale(study, policy)
        only_queued = queued_only or (batched and not asks)
        if study.user_attrs.get(HALTED_ATTR):
            return
        if not wants_work(study, budget, queued_only=only_queued):
            # a trial taken by a worker that died before recording itself becomes stale (and is
            # re-queued by the reap above) only after lease.grace_s: wait for it rather than leave it
            wait = lease.untaken_wait(study, policy)
            if wait is None:
                return
            time.sleep(min(wait + 0.05, 1.0))
            continue
        if batched:
            trials = claim_population(study, objective, holder, budget, queued_only) if asks else \
                claim_batch(study, objective, holder)
            run = objective
            if not trials:
                continue
        else:
            trial = _ask(study)
            record_holder(trial, holder)
            # a new trial where the queue emptied meanwhile (queued_only) or beyond the budget is not run
            if not lease.was_queued(study, trial) and (queued_only or over_budget(study, trial, budget)):
                lease.give_back(study, trial)
                continue
            trials, run = [trial], functools.partial(_one, objective)
        try:
            run_batch(study, trials, run, signals=signals, trial_seed=trial_seed, policy=policy)
        except optuna.exceptions.UpdateFinishedTrialError:
            # another process failed the trial as stale while it ran (its holder looked dead, e.g.
            # a remote worker paused past the grace period) and re-queued it: the retry owns it now
            log.warning("trial %s was failed by another process while it ran; its result is dropped",
                        ", ".join(str(t.number) for t in trials))


def _one(objective: Callable[[optuna.Trial], float], trials: list[optuna.Trial]) -> list[float]:
    return [objective(trials[0])]


def run_batch(study: optuna.Study, trials: list[optuna.Trial],
              objective: Callable[[list[optuna.Trial]], list[float]], *,
              signals: StopSignals, trial_seed: Callable[[int], int], policy: lease.LeasePolicy) -> None:
    """Run `objective(trials)` under a heartbeat per trial and tell each trial its outcome:
    COMPLETE with its value (FAIL for a NaN value); for what the objective raises, every trial
    alike: PRUNED, or FAIL with `fail_reason`. Interrupted trials and those that hit a code error
    are re-queued and the exception re-raised; a code error also halts the study. The trials of
    a batch of several record each other's numbers (`batch`) and the batch's seconds."""
    for trial in trials:
        if "seed" not in trial.user_attrs:
            trial.set_user_attr("seed", trial_seed(trial.number))
        if len(trials) > 1:
            trial.set_user_attr(BATCH_ATTR, [t.number for t in trials])
    start = (time.perf_counter(), time.process_time())

    def finish_all(state: TrialState, values: list[float] | None = None, **attrs: str) -> list[FrozenTrial]:
        finished = (_finish_unless_taken(study, trial, start, state, value=value, **attrs)
                    for trial, value in zip(trials, values or [None] * len(trials), strict=True))
        return [frozen for frozen in finished if frozen is not None]

    def requeue_all(finished: list[optuna.trial.FrozenTrial], reason: str) -> None:
        for frozen in finished:
            lease.requeue(study, frozen, policy=policy, reason=reason)

    with contextlib.ExitStack() as beats:
        for trial in trials:
            beats.enter_context(lease.heartbeat(study, trial, policy.heartbeat_s))
        try:
            with signals.interruptible():
                values = objective(trials)
        except optuna.TrialPruned as exc:
            finish_all(TrialState.PRUNED, prune_reason=str(exc))
        except KeyboardInterrupt:
            reason = f"interrupted by {signals.received or 'SIGINT'}"
            requeue_all(finish_all(TrialState.FAIL, fail_reason=reason), reason)
            raise
        except optuna.exceptions.UpdateFinishedTrialError:
            raise
        except WorkLost as exc:
            requeue_all(finish_all(TrialState.FAIL, fail_reason=str(exc)), str(exc))
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
            failed = finish_all(TrialState.FAIL, fail_reason=f"code error: {error}")
            study.set_user_attr(HALTED_ATTR, f"trial {trials[0].number}: {error}")
            requeue_all(failed, "code error")
            raise
        else:
            _tell_values(study, trials, values, start)


def _tell_values(study: optuna.Study, trials: list[optuna.Trial], values: list, start: tuple[float, float]) -> None:
    """Each trial its value: COMPLETE (FAIL for NaN), PRUNED for an optuna.TrialPruned."""
    for trial, value in zip(trials, values, strict=True):
        pruned = isinstance(value, optuna.TrialPruned)
        _finish_unless_taken(study, trial, start, TrialState.PRUNED if pruned else TrialState.COMPLETE,
                             value=None if pruned else value, **({"prune_reason": str(value)} if pruned else {}))


def _finish_unless_taken(study: optuna.Study, trial: optuna.Trial, start: tuple[float, float], state: TrialState,
                         value: float | list[float] | None = None, **attrs: str) -> optuna.trial.FrozenTrial | None:
    """_finish, or None where another process failed the trial as stale while it ran (run_trials):
    the retry owns it now and this result is dropped."""
    try:
        return _finish(study, trial, start, state, value=value, **attrs)
    except optuna.exceptions.UpdateFinishedTrialError:
        log.warning("trial %d was failed by another process while it ran; its result is dropped", trial.number)
        return None


def _finish(study: optuna.Study, trial: optuna.Trial, start: tuple[float, float], state: TrialState,
            value: float | list[float] | None = None, **attrs: str) -> optuna.trial.FrozenTrial:
    """Tell the outcome, with the wall and CPU seconds of the objective (cpu_s: this process's
    time.process_time, which includes the training the objective ran in-process)."""
    seconds = time.perf_counter() - start[0]
    for key, text in {**attrs, "objective_s": seconds, "cpu_s": time.process_time() - start[1]}.items():
        trial.set_user_attr(key, text)
    if state == TrialState.COMPLETE:
        frozen = study.tell(trial, value, skip_if_finished=True)      # a NaN value makes it FAIL
    else:
        frozen = study.tell(trial, state=state, skip_if_finished=True)
    detail = f"value {', '.join(f'{v:.6g}' for v in frozen.values)}" if frozen.state == TrialState.COMPLETE else \
        frozen.user_attrs.get("diverged") or next(iter(attrs.values()), "")
    log.info("trial %d %s %s (%.2f s)", trial.number, frozen.state.name, detail, seconds)
    return frozen
