"""The Optuna sampler and pruner of a study definition.

The sampler draws a trial's parameters with an Optuna sampler seeded from the study's seed and the
trial's draw number: how many trials before it were drawn rather than re-queued (a killed trial's
retry keeps its parameters and draws nothing). What a trial samples is then a function of the
study's history, not of which worker process asked or how often the study was resumed: a
one-worker study killed and resumed samples what an uninterrupted one does, and a resumed random
sampler never replays its draws. With several workers the history itself depends on timing (which
trials finished when), as with any parallel sampler.
"""
from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
import optuna

from hpo.execution import lease
from hpo.studies.definition import StudyDefinition
from hpo.studies.specs import SamplerSpec


def make_sampler(spec: SamplerSpec, seed: int) -> optuna.samplers.BaseSampler:
    """The study's sampler (module docstring): `spec`'s kind, seeded per trial from `seed`."""
    return TrialSeededSampler(lambda trial_seed: _sampler(spec, trial_seed), seed)


class TrialSeededSampler(optuna.samplers.BaseSampler):
    """Delegates each trial to `make(seed)`, a sampler made for that trial with a seed derived from
    (`seed`, the trial's draw number, module docstring). The samplers used here keep no state beyond
    their random stream (they read the study's trials from the storage), so a fresh one per trial
    loses nothing."""

    def __init__(self, make: Callable[[int], optuna.samplers.BaseSampler], seed: int):
        self._make, self._seed = make, seed
        self._number: int | None = None
        self._inner: optuna.samplers.BaseSampler | None = None

    def _for(self, study: optuna.Study, trial) -> optuna.samplers.BaseSampler:
        if trial.number != self._number:
            entropy = [self._seed, draw_number(study, trial.number)]
            seed = int(np.random.SeedSequence(entropy).generate_state(1)[0] % 2**31)
            self._number, self._inner = trial.number, self._make(seed)
        return self._inner

    def infer_relative_search_space(self, study, trial):
        return self._for(study, trial).infer_relative_search_space(study, trial)

    def sample_relative(self, study, trial, search_space):
        return self._for(study, trial).sample_relative(study, trial, search_space)

    def sample_independent(self, study, trial, param_name, param_distribution):
        return self._for(study, trial).sample_independent(study, trial, param_name, param_distribution)

    def before_trial(self, study, trial) -> None:
        self._for(study, trial).before_trial(study, trial)

    def after_trial(self, study, trial, state, values) -> None:
        self._for(study, trial).after_trial(study, trial, state, values)

    def reseed_rng(self) -> None:
        """Nothing to reseed: every trial's stream is fixed by its draw number (a worker process
        that optuna forks keeps the same draws, as it should)."""


def draw_number(study: optuna.Study, number: int) -> int:
    """How many trials before trial `number` were drawn, not re-queued retries of killed or failed ones."""
    return sum(t.number < number and lease.retried_from(t) is None for t in study.get_trials(deepcopy=False))


def _sampler(spec: SamplerSpec, seed: int) -> optuna.samplers.BaseSampler:
    if spec.name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if spec.name == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, n_startup_trials=spec.startup_trials)
    if spec.name == "gp":
        return optuna.samplers.GPSampler(seed=seed, n_startup_trials=spec.startup_trials)
    # constant_liar: running trials count as bad guesses, so parallel workers spread out
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.startup_trials, multivariate=True,
                                      constant_liar=True)


def make_pruner(definition: StudyDefinition) -> optuna.pruners.BasePruner:
    """The pruner over the trial's intermediate values: training steps (their unit:
    `problem.report_every`) or, for wilcoxon, seed indices."""
    spec, every = definition.pruner, definition.problem.report_every
    if spec.name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=spec.startup_trials,
                                           n_warmup_steps=spec.warmup_evaluations * every)
    if spec.name == "wilcoxon":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.pruners.WilcoxonPruner(p_threshold=spec.p_threshold, n_startup_steps=spec.n_startup_steps)
    if spec.name == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=spec.min_evaluations * every,
                                                      reduction_factor=spec.reduction_factor)
    return optuna.pruners.NopPruner()
