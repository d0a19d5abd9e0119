"""Reading a sweep: per-method counts, throughput and ETA, running and failed cells, each variant's
tuning score next to its test-seed median (`status`, `sweep status`), the list of sweeps, and one
row per cell with every metric (`results`, what reports read). Read-only on the storage."""
from __future__ import annotations

import dataclasses
import datetime
import statistics
from dataclasses import dataclass, field
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from envs.errors import InputError
from hpo.execution import lease, storage
from hpo.studies.definition import StudyDefinition
from hpo.studies.store import open_study


def latest_attempts(study: optuna.Study) -> dict[str, FrozenTrial]:
    """Each cell's latest trial (a retry supersedes the attempt it retries)."""
    latest: dict[str, FrozenTrial] = {}
    for trial in study.get_trials(deepcopy=False):
        if "cell" in trial.user_attrs:
            latest[trial.user_attrs["cell"]["key"]] = trial
    return latest


CELL_STATES = {TrialState.COMPLETE: "done", TrialState.RUNNING: "running", TrialState.WAITING: "pending",
               TrialState.FAIL: "failed"}


@dataclass
class SweepStatus:
    name: str
    benchmark: str
    source: str
    steps: int
    counts: dict[str, dict[str, int]]          # method -> state -> cells
    cells_per_hour: float | None
    eta_s: float | None
    runs: list[dict[str, Any]]
    configs: list[dict[str, Any]] = field(default_factory=list)
    baseline: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def all_failed(self) -> bool:
        """No cell is done and some failed: the command that ran it did not succeed."""
        states = [counts for counts in self.counts.values()]
        return not any(c.get("done", 0) for c in states) and any(c.get("failed", 0) for c in states)

    def text(self) -> str:
        lines = [f"sweep {self.name}: {self.benchmark}, config {self.source}, {self.steps} steps per cell"]
        for method, counts in self.counts.items():
            lines.append(f"  {method:<9} " + ", ".join(f"{state} {n}" for state, n in counts.items()))
        if self.cells_per_hour:
            eta = f", ETA {datetime.timedelta(seconds=round(self.eta_s))}" if self.eta_s else ""
            lines.append(f"  throughput {self.cells_per_hour:.1f} cells/h{eta}")
        for run in self.runs:
            if run["state"] == "stale":
                lines.append(f"  stale: {run['method']} seed {run['seed']} ({run['config']}): {run['stale']}; "
                             f"`sec-hpo sweep resume {self.name}` trains it again")
            if run["state"] == "running":
                lines.append(f"  running: {run['method']} seed {run['seed']} ({run['config']}) at step "
                             f"{run.get('progress_steps') or 0}/{self.steps}")
            elif run["state"] == "failed":
                lines.append(f"  failed: {run['method']} seed {run['seed']} ({run['config']}): {run.get('error')}")
        for config in self.configs:
            if config["tuning_value"] is None:
                continue
            medians = ", ".join(f"{m} {v:.5g}" for m, v in config["test_median"].items())
            lines.append(f"  {config['label']}: tuning score {config['tuning_value']:.5g}; test-seed median "
                         f"({config['test_case']}) {medians or 'n/a (no cell done)'}")
        return "\n".join(lines)


def status(name: str, *, storage_url: str | None = None, definition: StudyDefinition | None = None) -> SweepStatus:
    """The sweep's status (`definition`: the one the caller has just stored, else the stored one)."""
    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True, definition=definition)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep (see `sec-hpo study status {name}`)")
    problem = definition.problem
    latest = latest_attempts(study)
    runs = []
    counts = {m: {"done": 0, "running": 0, "failed": 0, "pending": 0} for m in problem.methods}
    stale = {trial.number: reason for trial, reason in lease.stale_trials(study, definition.lease)}
    for trial in latest.values():
        cell, state = trial.user_attrs["cell"], CELL_STATES.get(trial.state, trial.state.name.lower())
        if trial.number in stale:
            state = "stale"      # its holder is gone: `sweep resume` re-queues it
        counts.setdefault(cell["method"], {}).setdefault(state, 0)
        counts[cell["method"]][state] += 1
        metrics = trial.user_attrs.get("metrics", {})
        runs.append({"config": cell["config"], "method": cell["method"], "seed": cell["seed"], "state": state,
                     "metrics": {case: m["mean_reward"] for case, m in metrics.items()},
                     "progress_steps": trial.user_attrs.get("progress_steps"), "error": trial.user_attrs.get("error"),
                     "run_dir": trial.user_attrs.get("run_dir"), "stale": stale.get(trial.number)})
    done = [t for t in latest.values() if t.state == TrialState.COMPLETE and t.datetime_start and t.datetime_complete]
    rate = eta = None
    if done:
        # the cells of a batch (engine batched) share their batch's time
        busy_s = sum((t.datetime_complete - t.datetime_start).total_seconds()
                     / len(t.user_attrs.get(lease.BATCH_ATTR, [t.number])) for t in done)
        rate = 3600.0 * len(done) / max(busy_s, 1e-9) * definition.workers
        left = sum(t.state in (TrialState.RUNNING, TrialState.WAITING) and t.number not in stale
                   for t in latest.values())
        eta = 3600.0 * left / rate if left else None
    primary = problem.primary_test_case
    configs = []
    for variant in problem.variants:
        medians = {}
        for method in problem.methods:
            values = [r["metrics"][primary] for r in runs if r["config"] == variant.label and r["method"] == method
                      and r["state"] == "done" and primary in r["metrics"]]
            if values:
                medians[method] = statistics.median(values)
        configs.append({"label": variant.label, "tuning_value": variant.tuning_value, "test_case": primary,
                        "test_median": medians})
    return SweepStatus(name, definition.benchmark, problem.source, problem.steps, counts, rate, eta,
                       sorted(runs, key=lambda r: (r["config"], r["method"], r["seed"])), configs,
                       study.user_attrs.get("baseline", {}))


def list_sweeps(*, storage_url: str | None = None) -> list[SweepStatus]:
    url = storage.resolve_url(storage_url)
    if not storage.database_exists(url):
        return []
    return [status(name, storage_url=url) for name in storage.study_names(storage.open_storage(url, read_only=True))
            if _is_sweep(url, name)]


def _is_sweep(url: str, name: str) -> bool:
    study = storage.load_study(storage.open_storage(url, read_only=True), name)
    return study.user_attrs.get("definition", {}).get("method") == "sweep"


@dataclass
class SweepResults:
    """Everything the report stage needs from a sweep: one row per cell and the baseline."""

    name: str
    definition: StudyDefinition
    cells: Any                                   # pandas DataFrame
    baseline: dict[str, dict[str, Any]]          # test case -> baseline summary


def results(name: str, *, storage_url: str | None = None) -> SweepResults:
    """Per cell: config, method, seed, key, state, run_dir, error, progress_steps (training steps
    reached, where reported), duration_s and cpu_s (wall and its worker's CPU seconds of the cell's
    latest attempt, where it ended; with the batched engine its batch's), batch_cells (the cells
    run in that batch, 1 without one) and `<test case>:<metric>` columns."""
    import pandas as pd

    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep")
    rows = []
    for trial in latest_attempts(study).values():
        cell = trial.user_attrs["cell"]
        row = {"config": cell["config"], "method": cell["method"], "seed": cell["seed"], "key": cell["key"],
               "state": CELL_STATES.get(trial.state, trial.state.name.lower()),
               "run_dir": trial.user_attrs.get("run_dir"), "error": trial.user_attrs.get("error"),
               "progress_steps": trial.user_attrs.get("progress_steps"),
               "duration_s": (trial.datetime_complete - trial.datetime_start).total_seconds()
               if trial.datetime_complete and trial.datetime_start else None,
               "cpu_s": trial.user_attrs.get("cpu_s"),
               "batch_cells": len(trial.user_attrs.get(lease.BATCH_ATTR) or [trial.number])}
        for case, metrics in trial.user_attrs.get("metrics", {}).items():
            row.update({f"{case}:{key}": value for key, value in metrics.items() if key != "test_case"})
        rows.append(row)
    frame = pd.DataFrame(rows)
    frame = frame.sort_values(["config", "method", "seed"]).reset_index(drop=True) if rows else frame
    return SweepResults(name, definition, frame, study.user_attrs.get("baseline", {}))
