"""The value objects of a study definition (hpo.studies.definition parses them): the sampler,
the pruner, the seed pool, the failure rule, each objective and the selection of a
multi-objective study's best trial, and the limits they are checked against. A leaf module: it
imports nothing of the rest of hpo, so the parsers, the engine, the results and the objectives
can all read it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

SAMPLERS = ("tpe", "random", "cmaes", "gp")
PRUNER_OPTIONS = {"none": (), "median": ("startup_trials", "warmup_evaluations"),
                  "successive_halving": ("min_evaluations", "reduction_factor"),
                  "wilcoxon": ("p_threshold", "n_startup_steps")}
PRUNER_AXES = {"none": None, "median": "training_steps", "successive_halving": "training_steps", "wilcoxon": "seeds"}
METRICS = {"mean_reward": "maximize", "mean_reward_noise_free": "maximize", "rms_error": "minimize"}
AGGREGATES = ("mean", "median", "iqm", "quantile", "median_failures", "failure_rate")
FAILURE_AGGREGATES = ("median_failures", "failure_rate")
MAX_SEED = 2**32 - 1          # numpy's seed range; trial seeds wrap around inside it
MAX_POOL = 100_000           # seeds in a pool (sweeps check each of theirs against it)
MAX_TRIALS = 10_000_000
MAX_WORKERS = 4096
# objective options every benchmark's test cases count with; checked here so that a bad count is
# refused when the file is read, before the study exists


@dataclass(frozen=True)
class SamplerSpec:
    name: str = "tpe"
    startup_trials: int = 10        # random trials before the model-based sampler takes over


@dataclass(frozen=True)
class PrunerSpec:
    name: str = "none"
    startup_trials: int = 5         # median: trials that are never pruned
    warmup_evaluations: int = 1     # median: evaluations of a trial before it can be pruned
    min_evaluations: int = 1        # successive halving: evaluations of the first rung
    reduction_factor: int = 3       # successive halving: 1/reduction_factor of the trials go on
    p_threshold: float = 0.1        # wilcoxon: prune when the one-sided p-value is below it
    n_startup_steps: int = 2        # wilcoxon: seeds of a trial before it can be pruned
    axis: str | None = None         # what the pruner's steps count (PRUNER_AXES; set by the parser)


@dataclass(frozen=True)
class SeedPool:
    """The tuning seeds low..high (inclusive)."""

    low: int
    high: int

    @classmethod
    def default(cls, study_seed: int) -> SeedPool:
        # far above the small seeds people give sweeps (e.g. 100-131), so those stay test seeds
        low = 1_000_000 + 1000 * (study_seed % 1_000_000)
        return cls(low, low + 999)

    @property
    def size(self) -> int:
        return self.high - self.low + 1

    def text(self) -> str:
        return f"{self.low}-{self.high}"

    def draw(self, count: int, seed: int | None) -> list[int]:
        """`count` distinct seeds of the pool: drawn with `seed`, or (None) its first ones."""
        if seed is None:
            return list(range(self.low, self.low + count))
        picks = np.random.default_rng(seed).choice(self.size, size=count, replace=False)
        return [self.low + int(k) for k in picks]


@dataclass(frozen=True)
class FailureSpec:
    """A seed fails when its metric is worse than `threshold`, or than `baseline_factor` times the
    baseline PI's metric on the same test-case run."""

    baseline_factor: float | None = None
    threshold: float | None = None


@dataclass(frozen=True)
class ObjectiveSpec:
    test_case: str = "hpo"
    options: dict[str, Any] = field(default_factory=dict)
    seeds_per_trial: int = 1
    seed_pool: SeedPool = SeedPool.default(0)   # the parser derives the default from the study's seed
    metric: str = "mean_reward"
    aggregate: str = "mean"
    quantile: float = 0.25                 # aggregate quantile: the fraction of seeds worse than it
    failure: FailureSpec | None = None
    on_diverged: str = "prune"

    @property
    def direction(self) -> str:
        return "minimize" if self.aggregate == "failure_rate" else METRICS[self.metric]


# keys every entry of a multi-objective study shares: they decide the test-case runs of a trial
TRIAL_KEYS = ("test_case", "options", "seeds_per_trial", "seed_pool", "failure", "on_diverged")


@dataclass(frozen=True)
class SelectSpec:
    """Which Pareto trial of a multi-objective study counts as best: the best on `objective`, or
    the largest weighted sum (`weights`, minimised objectives negated)."""

    objective: int | None = 0
    weights: tuple[float, ...] | None = None

    def score(self, values: list[float], directions: tuple[str, ...]) -> float:
        signed = [v if d == "maximize" else -v for v, d in zip(values, directions)]
        if self.weights is None:
            return signed[self.objective]
        return float(sum(w * v for w, v in zip(self.weights, signed)))
