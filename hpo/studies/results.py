"""Reading a study: status (counts, best trial, running and stale trials), the trials table
(export) and the best trial's run file. Read-only on the storage."""
from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
import yaml
from optuna.trial import FrozenTrial, TrialState

from envs.errors import InputError
from hpo import lease, schema, storage
from hpo import workers as worker_pool
from hpo.studies.engine import open_study


@dataclass
class RunningTrial:
    number: int
    worker: int | None
    pid: int | None
    host: str | None
    age_s: float
    stale: str | None          # why it is stale, None while its holder lives


@dataclass
class StudyStatus:
    name: str
    storage_url: str
    budget: int
    counts: dict[str, int]
    best_number: int | None
    best_value: float | None
    best_params: dict[str, Any]
    running: list[RunningTrial]
    halted: str | None

    @property
    def finished(self) -> int:
        return self.counts.get("COMPLETE", 0) + self.counts.get("PRUNED", 0)

    def text(self) -> str:
        counts = ", ".join(f"{state} {n}" for state, n in self.counts.items() if n)
        lines = [f"study {self.name}: {self.finished}/{self.budget} finished ({counts or 'no trials'})"]
        if self.halted:
            lines.append(f"  halted on a code error: {self.halted}")
        if self.best_number is not None:
            params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.best_params.items())
            lines.append(f"  best: trial {self.best_number}, value {self.best_value:.6g} ({params})")
        for r in self.running:
            state = f"STALE: {r.stale}" if r.stale else "alive"
            lines.append(f"  running: trial {r.number} on worker {r.worker} (pid {r.pid}, {r.host}), "
                         f"{r.age_s:.0f} s, {state}")
        return "\n".join(lines)


def state_counts(trials: list[FrozenTrial]) -> dict[str, int]:
    """Trials per state; new trials given back unrun at a full budget are counted apart from FAIL."""
    counts = {state.name: 0 for state in TrialState}
    counts["GIVEN_BACK"] = 0
    for t in trials:
        counts["GIVEN_BACK" if t.user_attrs.get(lease.GIVEN_BACK) else t.state.name] += 1
    return counts


def status(name: str, *, storage_url: str | None = None) -> StudyStatus:
    url = storage.resolve_url(storage_url)
    study, definition = open_study(url, name, read_only=True)
    trials = study.get_trials(deepcopy=False)
    stale = {trial.number: reason for trial, reason in lease.stale_trials(study, definition.lease)}
    now = datetime.datetime.now()
    running = [RunningTrial(t.number, t.user_attrs.get("worker"), t.user_attrs.get("pid"), t.user_attrs.get("host"),
                            (now - t.datetime_start).total_seconds() if t.datetime_start else 0.0,
                            stale.get(t.number))
               for t in trials if t.state == TrialState.RUNNING]
    best = best_trial(study)
    return StudyStatus(name, url, definition.trials, state_counts(trials), best.number if best else None,
                       best.value if best else None, dict(best.params) if best else {}, running,
                       study.user_attrs.get(worker_pool.HALTED_ATTR))


def best_trial(study: optuna.Study) -> FrozenTrial | None:
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(complete, key=lambda t: t.value) if complete else None


def trials_frame(name: str, *, storage_url: str | None = None):
    """One row per trial: state, value, seed, holder, durations, retry origin, reasons, the
    sampled params (params_*, as the sampler names them), every setting the trial ran with
    (config_<field>: searched, fixed and default ones, by the run file's names; lr_decay_duration
    and final_lr_ratio are sampled and become lr_decay_end and final_learning_rate), every other
    user attr (attr_*) and the intermediate values (step_<training step>)."""
    import pandas as pd

    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    problem = definition.problem
    rows = []
    for t in study.get_trials(deepcopy=False):
        duration = (t.datetime_complete - t.datetime_start).total_seconds() \
            if t.datetime_complete and t.datetime_start else None
        row: dict[str, Any] = {"number": t.number, "state": t.state.name, "value": t.value,
                               "retry_of": lease.retried_from(t), "datetime_start": t.datetime_start,
                               "datetime_complete": t.datetime_complete, "duration_s": duration}
        row.update({f"params_{k}": v for k, v in t.params.items()})
        if len(t.params) == len(problem.searched):    # a trial given back or killed early drew none or some
            row.update({f"config_{k}": v for k, v in problem.trial_config(t).items()})
        row.update({f"attr_{k}": json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in t.user_attrs.items()})
        row.update({f"step_{step}": value for step, value in sorted(t.intermediate_values.items())})
        rows.append(row)
    frame = pd.DataFrame(rows)
    if len(frame):
        frame["retry_of"] = frame["retry_of"].astype("Int64")
    return frame


def top_trials(name: str, k: int, *, storage_url: str | None = None) -> list[FrozenTrial]:
    """The `k` COMPLETE trials of highest value, best first (ties: the earlier trial first)."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"--top = {k!r} must be an integer >= 1")
    study, _ = open_study(storage.resolve_url(storage_url), name, read_only=True)
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return sorted(complete, key=lambda t: (-t.value, t.number))[:k]


def trials_text(trials: list[FrozenTrial]) -> str:
    """One line per trial: number, value, seed, state and params."""
    lines = [f"{'trial':>6} {'value':>12} {'seed':>10}  {'state':<8} params"]
    for t in trials:
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in t.params.items())
        value = f"{t.value:.6g}" if t.value is not None else "-"
        lines.append(f"{t.number:>6} {value:>12} {t.user_attrs.get('seed', '-')!s:>10}  {t.state.name:<8} {params}")
    return "\n".join(lines)


@dataclass
class StudySummary:
    name: str
    method: str | None            # None: a study not made by `sec-hpo study launch`
    benchmark: str | None
    budget: int | None
    counts: dict[str, int]
    best_value: float | None

    def line(self) -> str:
        counts = ", ".join(f"{state} {n}" for state, n in self.counts.items() if n) or "no trials"
        best = f"best {self.best_value:.6g}" if self.best_value is not None else "no complete trial"
        kind = f"{self.benchmark} {self.method}" if self.method else "(not a sec-hpo study)"
        budget = f"budget {self.budget}" if self.budget is not None else ""
        return "  ".join(part for part in (self.name, kind, budget, counts, best) if part)


def list_studies(*, storage_url: str | None = None) -> list[StudySummary]:
    """Every study of the storage: name, benchmark and method, budget, trials per state, best value."""
    opened = storage.open_storage(storage.resolve_url(storage_url), read_only=True)
    summaries = []
    for name in storage.study_names(opened):
        study = storage.load_study(opened, name)
        trials = study.get_trials(deepcopy=False)
        definition = study.user_attrs.get("definition") or {}
        best = best_trial(study)
        summaries.append(StudySummary(name, definition.get("method"), definition.get("benchmark"),
                                      definition.get("trials"), state_counts(trials),
                                      best.value if best else None))
    return summaries


def check_output_file(option: str, out: Path) -> Path:
    """An output file path whose directory exists and that is not a directory itself."""
    if not out.parent.is_dir():
        raise InputError(f"{option}: directory {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"{option}: {out} is a directory; give a file name")
    return out


def export(name: str, *, fmt: str, out: str | Path | None = None, storage_url: str | None = None) -> Path:
    """Write the trials table (`trials_frame`) as csv or parquet; returns the file."""
    schema.check_choice("--format", fmt, ("csv", "parquet"))
    out = check_output_file("--out", Path(out) if out is not None else Path(f"{storage.check_study_name(name)}_trials.{fmt}"))
    frame = trials_frame(name, storage_url=storage_url)
    from hpo.atomic import write_atomic
    with write_atomic(out, "--out") as tmp:
        if fmt == "csv":
            frame.to_csv(tmp, index=False)
        else:
            frame.to_parquet(tmp, index=False)
    return out


def best(name: str, *, out: str | Path, storage_url: str | None = None) -> Path:
    """Write the best trial's configuration: a run file (hpo.schema) for agents, which `sec-hpo
    train --config` and sweeps read; for pi the gains under `config`."""
    out = check_output_file("--out", Path(out))
    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    trial = best_trial(study)
    if trial is None:
        raise InputError(f"study {name!r} has no complete trial yet")
    data = definition.problem.best_run_file(definition, trial)
    header = f"# best trial {trial.number} of study {name}: value {trial.value:.6g}, trial seed {trial.user_attrs.get('seed')}\n"
    from hpo.atomic import write_atomic
    with write_atomic(out, "--out") as tmp:
        tmp.write_text(header + yaml.safe_dump(data, sort_keys=False))
    return out
