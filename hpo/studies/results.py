"""Reading a study: status (counts, best trial, the spread over seeds of the best trials, the
Pareto front of a multi-objective study, the budget spent, running and stale trials), the trials
table (export) and the best trial's run file. Read-only on the storage."""
from __future__ import annotations

import dataclasses
import datetime
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import yaml
from optuna.trial import FrozenTrial, TrialState

from envs.errors import InputError
from hpo.agents import schema
from hpo.common import atomic
from hpo.execution import lease, storage, workers
from hpo.studies.definition import StudyDefinition, parse_definition
from hpo.studies.objectives import PAPER_TRAIN_STEPS
from hpo.studies.specs import SelectSpec
from hpo.studies.store import open_study

SPREAD_TRIALS = 3          # status: the best trials whose spread over seeds it shows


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
    objectives: list[str] = dataclasses.field(default_factory=list)   # "metric aggregate (direction)"
    best_values: list[float] = dataclasses.field(default_factory=list)
    spread: list[str] = dataclasses.field(default_factory=list)       # the best trials' seeds, one line each
    pareto: list[tuple[int, list[float]]] = dataclasses.field(default_factory=list)
    spent: dict[str, float] = dataclasses.field(default_factory=dict)  # train_steps, eval_steps, cpu_s

    @property
    def finished(self) -> int:
        return self.counts.get("COMPLETE", 0) + self.counts.get("PRUNED", 0)

    def text(self) -> str:
        counts = ", ".join(f"{state} {n}" for state, n in self.counts.items() if n)
        lines = [f"study {self.name}: {self.finished}/{self.budget} finished ({counts or 'no trials'})"]
        if self.halted:
            lines.append(f"  halted on a code error: {self.halted}")
        if self.best_number is not None:
            params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                               for k, v in self.best_params.items())
            values = ", ".join(f"{v:.6g}" for v in self.best_values)
            lines.append(f"  best: trial {self.best_number}, value{'s' if len(self.best_values) > 1 else ''} "
                         f"{values} ({params})")
        if len(self.objectives) > 1:
            lines.append(f"  objectives: {'; '.join(self.objectives)}")
            lines.append(f"  Pareto front ({len(self.pareto)} trials): " + "; ".join(
                f"trial {n} ({', '.join(f'{v:.5g}' for v in values)})" for n, values in self.pareto))
        lines.extend(f"  {line}" for line in self.spread)
        if self.spent:
            spent = self.spent
            lines.append(f"  spent: {spent['train_steps']:.4g} training + {spent['eval_steps']:.4g} test env steps, "
                         f"{spent['cpu_s']:.4g} CPU s (every trial, pruned and failed included); training steps "
                         f"= {spent['train_steps'] / PAPER_TRAIN_STEPS:.2e} of the paper's 12 000 x 5e5")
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


def status(name: str, *, storage_url: str | None = None, definition: StudyDefinition | None = None) -> StudyStatus:
    """Study `name`'s trials, leases and budget (`definition`: its stored one, where the caller has it)."""
    url = storage.resolve_url(storage_url)
    study, definition = open_study(url, name, read_only=True, definition=definition)
    trials = study.get_trials(deepcopy=False)
    stale = {trial.number: reason for trial, reason in lease.stale_trials(study, definition.lease)}
    now = datetime.datetime.now()
    running = [RunningTrial(t.number, t.user_attrs.get("worker"), t.user_attrs.get("pid"), t.user_attrs.get("host"),
                            (now - t.datetime_start).total_seconds() if t.datetime_start else 0.0,
                            stale.get(t.number))
               for t in trials if t.state == TrialState.RUNNING]
    best = best_trial(study, definition)
    spent = {key: float(sum(t.user_attrs.get(key, 0) for t in trials))
             for key in ("train_steps", "eval_steps", "cpu_s")}
    multi = len(definition.objectives) > 1
    return StudyStatus(name, url, definition.trials, state_counts(trials), best.number if best else None,
                       best.values[0] if best else None, dict(best.params) if best else {}, running,
                       study.user_attrs.get(workers.HALTED_ATTR),
                       objectives=[f"{o.metric} {o.aggregate} ({o.direction})" for o in definition.objectives],
                       best_values=list(best.values) if best else [],
                       spread=[seed_spread(t, definition) for t in ranked_trials(study, definition)[:SPREAD_TRIALS]],
                       pareto=[(t.number, list(t.values)) for t in sorted(study.best_trials, key=lambda t: t.number)]
                       if multi else [],
                       spent=spent)


def seed_spread(trial: FrozenTrial, definition: StudyDefinition) -> str:
    """'trial 7: mean_reward over 3 seeds: min -0.04, median -0.035, max -0.031 (failed 1/3)'."""
    metric = definition.objective.metric
    values = trial.user_attrs.get(f"seed_{metric}", [])
    if not values:
        return f"trial {trial.number}: no per-seed {metric} stored"
    low, middle, high = np.quantile(values, [0, 0.5, 1])
    failed = trial.user_attrs.get("seed_failed")
    failures = f" (failed {sum(failed)}/{len(failed)})" if failed is not None else ""
    return (f"trial {trial.number}: {metric} over {len(values)} seed{'s' if len(values) > 1 else ''}: "
            f"min {low:.5g}, median {middle:.5g}, max {high:.5g}{failures}")


def selection_score(trial: FrozenTrial, definition: StudyDefinition) -> float:
    """How good a complete trial is for `best` and rankings: its value in the direction of
    improvement, or the study's selection rule over its values (multi-objective)."""
    rule = definition.select or SelectSpec()
    return rule.score(list(trial.values), definition.directions)


def ranked_trials(study: optuna.Study, definition: StudyDefinition) -> list[FrozenTrial]:
    """The complete trials, best first (`selection_score`)."""
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return sorted(complete, key=lambda t: -selection_score(t, definition))


def best_trial(study: optuna.Study, definition: StudyDefinition) -> FrozenTrial | None:
    """The best complete trial; for several objectives the Pareto trial the selection rule picks."""
    front = study.best_trials if len(definition.objectives) > 1 else \
        study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(front, key=lambda t: selection_score(t, definition)) if front else None


def trials_frame(name: str, *, storage_url: str | None = None):
    """One row per trial: state, value, seed, holder, durations, retry origin, reasons, the
    sampled params (params_*, as the sampler names them), every setting the trial ran with
    (config_<field>: searched, fixed and default ones, by the run file's names; lr_decay_duration
    and final_lr_ratio are sampled and become lr_decay_end and final_learning_rate), every other
    user attr (attr_*) and the intermediate values (step_<training step>)."""
    import pandas as pd

    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    problem = definition.problem
    multi = len(definition.objectives) > 1
    pareto = {t.number for t in study.best_trials} if multi else set()
    metric = definition.objective.metric
    rows = []
    for t in study.get_trials(deepcopy=False):
        duration = (t.datetime_complete - t.datetime_start).total_seconds() \
            if t.datetime_complete and t.datetime_start else None
        row: dict[str, Any] = {"number": t.number, "state": t.state.name, "value": None if multi else t.value,
                               "retry_of": lease.retried_from(t), "datetime_start": t.datetime_start,
                               "datetime_complete": t.datetime_complete, "duration_s": duration}
        if multi:
            row.update({f"value_{i}": v for i, v in enumerate(t.values or [None] * len(definition.objectives))})
            row["pareto"] = t.number in pareto
        # per-seed lists in seed order: the objective's metric, and the noise-free reward
        row["seed_values"] = json.dumps(t.user_attrs.get(f"seed_{metric}", []))
        row["seed_values_noise_free"] = json.dumps(t.user_attrs.get("seed_mean_reward_noise_free", []))
        row["env_steps"] = t.user_attrs.get("train_steps", 0) + t.user_attrs.get("eval_steps", 0)
        row.update({f"params_{k}": v for k, v in t.params.items()})
        if len(t.params) == len(problem.searched):    # a trial given back or killed early drew none or some
            row.update({f"config_{k}": v for k, v in problem.trial_config(t).items()})
        row.update({f"attr_{k}": json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in t.user_attrs.items()})
        row.update({f"step_{step}": value for step, value in sorted(t.intermediate_values.items())})
        rows.append(row)
    frame = pd.DataFrame(rows)
    if len(frame):
        frame["retry_of"] = frame["retry_of"].astype("Int64")
        # the budget spent up to each trial (trial order; pruned and failed trials count)
        frame["cumulative_env_steps"] = frame["env_steps"].cumsum()
        frame["cumulative_cpu_s"] = frame.get("attr_cpu_s", pd.Series(0.0, index=frame.index)).fillna(0).cumsum()
    return frame


def top_trials(name: str, k: int, *, storage_url: str | None = None) -> list[FrozenTrial]:
    """The `k` best COMPLETE trials (the study's selection rule for several objectives), best first."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"--top = {k!r} must be an integer >= 1")
    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    return ranked_trials(study, definition)[:k]


def trials_text(trials: list[FrozenTrial]) -> str:
    """One line per trial: number, value, seed, state and params."""
    lines = [f"{'trial':>6} {'value':>12} {'seed':>10}  {'state':<8} params"]
    for t in trials:
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in t.params.items())
        value = ", ".join(f"{v:.6g}" for v in t.values) if t.values else "-"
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
        best = best_trial(study, parse_definition(definition)) if definition else None
        summaries.append(StudySummary(name, definition.get("method"), definition.get("benchmark"),
                                      definition.get("trials"), state_counts(trials),
                                      best.value if best else None))
    return summaries


def export(name: str, *, fmt: str, out: str | Path | None = None, storage_url: str | None = None) -> Path:
    """Write the trials table (`trials_frame`) as csv or parquet; returns the file."""
    schema.check_choice("--format", fmt, ("csv", "parquet"))
    default = Path(f"{storage.check_study_name(name)}_trials.{fmt}")
    out = atomic.check_output_file("--out", Path(out) if out is not None else default)
    frame = trials_frame(name, storage_url=storage_url)
    with atomic.write_atomic(out, "--out") as tmp:
        if fmt == "csv":
            frame.to_csv(tmp, index=False)
        else:
            frame.to_parquet(tmp, index=False)
    return out


def best(name: str, *, out: str | Path, storage_url: str | None = None) -> Path:
    """Write the best trial's configuration: a run file (hpo.agents.schema) for agents, which `sec-hpo
    train --config` and sweeps read; for pi the gains under `config`."""
    out = atomic.check_output_file("--out", Path(out))
    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    trial = best_trial(study, definition)
    if trial is None:
        raise InputError(f"study {name!r} has no complete trial yet")
    data = definition.problem.best_run_file(definition, trial)
    values = ", ".join(f"{v:.6g}" for v in trial.values)
    rule = f" (Pareto trial chosen by select: {dataclasses.asdict(definition.select)})" if definition.select else ""
    header = (f"# best trial {trial.number} of study {name}: value{'s' if len(trial.values) > 1 else ''} {values}"
              f"{rule}, seeds {trial.user_attrs.get('seeds')}\n")
    with atomic.write_atomic(out, "--out") as tmp:
        tmp.write_text(header + yaml.safe_dump(data, sort_keys=False))
    return out
