"""Baseline studies (method pi): the benchmark's baseline PI with the trial's gains on the
objective test case, once per seed (its episodes re-seeded from the seed: loads, initial states
and noise), every trial on the same seeds. No training, so the only pruning is across seeds."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import optuna

from envs.errors import InputError
from envs.testcases import TestResult
from hpo.agents import schema
from hpo.studies.objectives import Spend, reseeded, score_seeds
from hpo.studies.parse import check_keys, flag, mapping
from hpo.studies.problem import Problem, make_test_case


@dataclass(frozen=True)
class GainRange:
    low: float
    high: float
    log: bool = False


def _gains_type(benchmark: str) -> type:
    from envs.registry import get_benchmark
    gains = get_benchmark(benchmark).baseline_gains
    if gains is None:
        raise InputError(f"method pi: the {benchmark} benchmark's baseline has no tunable gains")
    return gains


def _make_baseline(benchmark: str, gains):
    from envs.registry import get_benchmark
    return get_benchmark(benchmark).make_baseline(gains)


@dataclass(frozen=True)
class PIProblem(Problem):
    KEYS: ClassVar[list[str]] = ["search", "fixed"]
    shared_seeds: ClassVar[bool] = True

    benchmark: str
    search: dict[str, GainRange]
    fixed: dict[str, float] = field(default_factory=dict)

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> PIProblem:
        gain_names = [f.name for f in dataclasses.fields(_gains_type(benchmark))]
        for key in ("algo", "budget_steps", "evaluations"):
            if key in data:
                raise InputError(f"{key}: not used by method pi (no training)")
        search = data.get("search")
        if not isinstance(search, dict) or not search:
            raise InputError("search: empty search space; method pi needs {gain: {low, high, log}} for "
                             f"one or more of {', '.join(gain_names)}")
        ranges = {}
        for name, spec in search.items():
            if name not in gain_names:
                raise InputError(f"search: unknown gain {name!r}; searchable: {', '.join(gain_names)}")
            spec = mapping(f"search.{name}", spec)
            check_keys(spec, GainRange, f"search.{name}.")
            for key in ("low", "high"):
                if key not in spec:
                    raise InputError(f"search.{name}: missing field {key!r}")
            low = schema.parse_number(f"search.{name}.low", spec["low"])
            high = schema.parse_number(f"search.{name}.high", spec["high"])
            log_scale = flag(f"search.{name}.log", spec.get("log", False))
            if not low < high or (log_scale and low <= 0):
                raise InputError(f"search.{name}: need low < high{' and low > 0 (log scale)' if log_scale else ''}, "
                                 f"got [{low:g}, {high:g}]")
            ranges[name] = GainRange(low, high, log_scale)
        fixed = mapping("fixed", data.get("fixed") or {})
        for name, value in fixed.items():
            if name not in gain_names:
                raise InputError(f"fixed: unknown PI setting {name!r}; known: {', '.join(gain_names)}")
            if name in ranges:
                raise InputError(f"search: {name} is both searched and fixed")
            fixed[name] = schema.parse_number(f"fixed.{name}", value)
        return cls(benchmark, ranges, fixed)

    @property
    def searched(self) -> list[str]:
        return list(self.search)

    def to_dict(self) -> dict[str, Any]:
        return {"search": {name: dataclasses.asdict(r) for name, r in self.search.items()}, "fixed": self.fixed}

    def search_signature(self) -> dict[str, str]:
        return {name: f"[{r.low:g}, {r.high:g}]{' log' if r.log else ''}" for name, r in self.search.items()}

    def check_pruner(self, pruner) -> None:
        if pruner.axis == "training_steps":
            raise InputError(f"pruner.name = {pruner.name}: method pi trains nothing, so it has no learning curve; "
                             "use wilcoxon (across seeds) or none")

    def objective(self, definition, device: str = "cpu") -> PIObjective:
        return PIObjective(definition)

    def paper_params(self, definition) -> dict[str, Any]:
        """The authors' gains as the study's trial params."""
        paper = _gains_type(self.benchmark)()
        params = {name: getattr(paper, name) for name in self.searched}
        for name, value in params.items():
            r = self.search[name]
            if not r.low <= value <= r.high:
                raise InputError(f"--enqueue-paper: the authors' {name} = {value:g} is outside the searched "
                                 f"range [{r.low:g}, {r.high:g}]")
        return params

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """Every gain of the baseline: the searched ones from the trial, fixed ones, the authors' for the rest."""
        return dataclasses.asdict(_gains_type(self.benchmark)(**self.fixed, **trial.params))

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        return {"benchmark": definition.benchmark, "method": "pi", "config": {**self.fixed, **trial.params}}


class PIObjective:
    """The baseline with the trial's gains on the objective test case, re-seeded per seed."""

    def __init__(self, definition):
        self.definition, self.problem = definition, definition.problem
        objective = definition.objective
        self.test_case = make_test_case(definition.benchmark, objective.test_case, objective.options)
        self._baselines: dict[int, TestResult] = {}

    def __call__(self, trial: optuna.Trial) -> float | list[float]:
        p = self.problem
        gains = {name: trial.suggest_float(name, r.low, r.high, log=r.log) for name, r in p.search.items()}
        controller = _make_baseline(p.benchmark, _gains_type(p.benchmark)(**p.fixed, **gains))
        return score_seeds(trial, self.definition, self.definition.seeds_of(trial.user_attrs["seed"]),
                           lambda k, seed: reseeded(self.test_case, seed).run(controller), self.baseline, Spend())

    def baseline(self, seed: int) -> TestResult:
        """The authors' gains on the test case re-seeded with `seed` (once per seed and process)."""
        if seed not in self._baselines:
            self._baselines[seed] = reseeded(self.test_case, seed).run(_make_baseline(self.problem.benchmark, None))
        return self._baselines[seed]
