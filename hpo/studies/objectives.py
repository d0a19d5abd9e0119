"""What a trial does with its seeds, for every kind of problem: score each seed on the objective
test case, store every seed's metrics on the trial, report them to a seed-axis pruner, count the
budget spent, and aggregate the seeds into the trial's value(s) (definition docstring).

User attrs a trial gets (lists in seed order, kept when the trial is pruned or fails midway):
`seeds`, `seed_mean_reward`, `seed_mean_reward_noise_free`, `seed_rms_error`, `seed_failed` and
`failure_rate` (with a failure rule), `train_steps` and `eval_steps` (env steps, hpo.execution.workers adds
`cpu_s`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import optuna
import scipy.stats

from envs.testcases import TestCase, TestResult
from hpo.studies.definition import StudyDefinition
from hpo.studies.problem import diverged
from hpo.studies.specs import METRICS, ObjectiveSpec

SEED_METRICS = tuple(METRICS)       # what every seed stores, whatever the objective's metric
PAPER_TRAIN_STEPS = 12_000 * 500_000    # the paper's HPO: over 12 000 configurations x 5e5 steps


def worse(value: float, than: float, metric: str) -> bool:
    return value < than if METRICS[metric] == "maximize" else value > than


def aggregate(values: list[float], failed: list[bool] | None, objective: ObjectiveSpec) -> float:
    """The objective's aggregate over per-seed `values` of its metric (`failed`: per seed, from the
    failure rule)."""
    values_array = np.asarray(values, dtype=float)
    maximised = METRICS[objective.metric] == "maximize"
    how = objective.aggregate
    if how == "mean":
        return float(np.mean(values_array))
    if how == "median":
        return float(np.median(values_array))
    if how == "iqm":
        return float(scipy.stats.trim_mean(values_array, 0.25))   # rliable's interquartile mean
    if how == "quantile":
        # `quantile` of the seeds are worse: the low tail of a reward, the high tail of an error
        return float(np.quantile(values_array, objective.quantile if maximised else 1 - objective.quantile))
    if how == "median_failures":
        worst = -math.inf if maximised else math.inf
        return float(np.median(np.where(failed, worst, values_array)))
    return float(np.mean(failed))        # failure_rate


def reseeded(test_case: TestCase, seed: int) -> TestCase:
    """`test_case` with its episodes seeded anew from `seed` (same length, loads and noise drawn
    afresh; a fixed load profile stays and only its noise changes)."""
    seeds = [int(np.random.SeedSequence([int(seed), int(s)]).generate_state(1)[0]) for s in test_case.episode_seeds]
    return dataclasses.replace(test_case, episode_seeds=seeds)


@dataclass
class Spend:
    """Env steps a trial used (training and test-case runs), written to its user attrs."""

    train_steps: int = 0
    eval_steps: int = 0

    def write(self, trial: optuna.Trial) -> None:
        trial.set_user_attr("train_steps", self.train_steps)
        trial.set_user_attr("eval_steps", self.eval_steps)


def score_seeds(trial: optuna.Trial, definition: StudyDefinition, seeds: list[int],
                run_seed: Callable[[int, int], TestResult], baseline: Callable[[int], TestResult],
                spend: Spend) -> float | list[float]:
    """Run `run_seed(index, seed)` for each seed (its objective test-case result), store the
    per-seed metrics, report them to a seed-axis pruner, and return the trial's value (a list for
    a multi-objective study). `baseline(seed)` is the baseline PI's result on the same run, for a
    `baseline_factor` failure rule. A non-finite result is diverged (pruned or failed)."""
    objective = definition.objective
    trial.set_user_attr("seeds", seeds)
    per_seed: dict[str, list[float]] = {metric: [] for metric in SEED_METRICS}
    failed: list[bool] = []
    try:
        for k, seed in enumerate(seeds):
            try:
                result = run_seed(k, seed)
            except FloatingPointError as exc:
                failed_value = diverged(trial, f"seed {seed}: {exc}", objective.on_diverged)   # NaN: FAIL
                return failed_value if len(definition.objectives) == 1 else [failed_value] * len(definition.objectives)
            spend.eval_steps += result.steps
            for metric in SEED_METRICS:
                per_seed[metric].append(getattr(result, metric))
                trial.set_user_attr(f"seed_{metric}", per_seed[metric])
            if objective.failure is not None:
                failed.append(_failed(result, objective, lambda: baseline(seed)))
                trial.set_user_attr("seed_failed", failed)
                trial.set_user_attr("failure_rate", float(np.mean(failed)))
            if definition.pruner.axis == "seeds":
                trial.report(getattr(result, objective.metric), k)
                if trial.should_prune():
                    raise optuna.TrialPruned(f"seed {k + 1} of {len(seeds)}: worse than the best trial "
                                             f"(Wilcoxon p < {definition.pruner.p_threshold:g})")
    finally:
        spend.write(trial)
    values = [aggregate(per_seed[o.metric], failed, o) for o in definition.objectives]
    return values[0] if len(values) == 1 else values


def _failed(result: TestResult, objective: ObjectiveSpec, baseline: Callable[[], TestResult]) -> bool:
    rule, metric = objective.failure, objective.metric
    threshold = rule.threshold if rule.threshold is not None else rule.baseline_factor * getattr(baseline(), metric)
    return worse(getattr(result, metric), threshold, metric)
