"""Agent studies (method sec-ddpg / ddpg): a trial trains `seeds_per_trial` agents with the
hyperparameters the sampler draws from the schema's table and scores them on the objective.

`engine: batched` trains a trial's seeds as one batch (hpo.batched), then scores each seed as
the sb3 engine does. The batch ends together, so nothing is reported before every seed is
trained: learning-curve points within training (`evaluations` > 1) and the Wilcoxon pruner
(which stops drawing seeds) are refused with it."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import optuna

from envs.errors import InputError
from envs.testcases import TestResult
from hpo import schema
from hpo.studies.parse import count, mapping
from hpo.studies.objectives import Spend, score_seeds
from hpo.studies.problems import Problem, make_test_case


@dataclass(frozen=True)
class AgentProblem(Problem):
    KEYS: ClassVar[list[str]] = ["algo", "engine", "budget_steps", "evaluations", "search", "fixed"]

    method: str
    algo: str
    budget_steps: int
    evaluations: int = 1
    search: Any = "all"             # "all" (the paper's table) or a list of schema fields
    fixed: dict[str, Any] = field(default_factory=dict)
    engine: str = "sb3"             # schema.ENGINES

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> AgentProblem:
        algo = schema.check_choice("algo", data.get("algo", "ddpg"), schema.ALGOS)
        if "budget_steps" not in data:
            raise InputError("missing field 'budget_steps' (training steps per trial)")
        budget = count("budget_steps", data["budget_steps"], 1, 10**10)
        evaluations = count("evaluations", data.get("evaluations", 1), 1)
        if evaluations > budget:
            raise InputError(f"evaluations = {evaluations} must be in [1, budget_steps = {budget}]")
        engine = schema.check_choice("engine", data.get("engine", "sb3"), schema.ENGINES)
        if engine == "batched":
            from hpo.batched import check_supported
            check_supported(benchmark, algo)
            if evaluations > 1:
                raise InputError(f"evaluations = {evaluations}: engine batched trains to the end without "
                                 "intermediate evaluations; use evaluations 1 or engine sb3")
        search = data.get("search", "all")
        if search != "all":
            if not isinstance(search, list) or not all(isinstance(name, str) for name in search):
                raise InputError("search: expected 'all' or a list of hyperparameter names")
            for name in search:
                schema.field_for(name, method, algo)
        fixed = mapping("fixed", data.get("fixed") or {})
        for name in fixed:
            schema.field_for(name, method, algo)
        if search != "all":
            both = [name for name in search if name in fixed]
            if both:
                raise InputError(f"search: {both[0]} is both searched and fixed")
        # the fixed values must make a valid config with the table's defaults for the rest
        schema.validate(fixed, method, algo)
        problem = cls(method, algo, budget, evaluations, search, fixed, engine)
        if not problem.searched:
            raise InputError("search: empty search space (every searched field is fixed)")
        return problem

    @property
    def searched(self) -> list[str]:
        names = schema.search_fields(self.method, self.algo) if self.search == "all" else list(self.search)
        return [name for name in names if name not in self.fixed]

    @property
    def report_every(self) -> int:
        return max(1, self.budget_steps // self.evaluations)

    def to_dict(self) -> dict[str, Any]:
        return {"algo": self.algo, "budget_steps": self.budget_steps, "evaluations": self.evaluations,
                "search": self.search, "fixed": self.fixed, "engine": self.engine}

    def problem_signature(self) -> dict[str, Any]:
        signature = {"algo": self.algo, "budget_steps": self.budget_steps, "evaluations": self.evaluations}
        # the engine only where it is not the default, so studies made before the key keep their fingerprint
        return signature if self.engine == "sb3" else {**signature, "engine": self.engine}

    def check_pruner(self, pruner) -> None:
        if self.engine == "batched" and pruner.axis == "seeds":
            raise InputError(f"pruner.name = {pruner.name} stops a trial between seeds, but engine batched "
                             "trains a trial's seeds at once; use another pruner or engine sb3")

    def search_signature(self) -> dict[str, str]:
        return {name: f"{schema.FIELDS[name].kind} {schema.FIELDS[name].range_text()}" for name in self.searched}

    def objective(self, definition) -> AgentObjective:
        return AgentObjective(definition)

    def paper_params(self, definition) -> dict[str, Any]:
        """The paper's best configuration as the study's trial params."""
        config = schema.paper_config(definition.benchmark, self.method, self.algo)
        derived = {d.field: d for d in schema.DERIVED.values()}
        params = {}
        for name in self.searched:
            if name in derived:
                d = derived[name]
                params[d.name] = _invert(d, config[d.field], config[d.base])
            else:
                params[name] = config[name]
        return params

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """The schema config (every field) of `trial`: lr_decay_duration and final_lr_ratio in its
        params become lr_decay_end and final_learning_rate (hpo.schema.DERIVED)."""
        return schema.config_from_params(trial.params, self.method, self.fixed, self.algo)

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """A run file (hpo.schema) that `sec-hpo train --config` and sweeps read; its `seed` is the
        trial's first training seed, so that training it again reproduces the trial."""
        seeds = trial.user_attrs.get("seeds") or [trial.user_attrs["seed"]]
        return {"benchmark": definition.benchmark, "method": self.method, "algo": self.algo,
                "steps": self.budget_steps, "seed": int(seeds[0]), "config": self.trial_config(trial)}


def _invert(param: schema.DerivedParam, target: float, base: float) -> float:
    """The search value v with param.combine(v, base) = target (combine rises with v): bisection."""
    low, high = param.low, param.high
    for _ in range(200):
        middle = math.sqrt(low * high) if param.log else 0.5 * (low + high)
        if param.combine(middle, base) < target:
            low = middle
        else:
            high = middle
    return high


def batch_models(spec: schema.RunSpec, seeds: list[int]):
    """Train `seeds` of `spec` as one batch (hpo.batched); returns model(seed), the seed's SB3
    model, which raises the seed's TrainingDiverged where it diverged (as hpo.training.train
    would have)."""
    from hpo import batched
    from hpo.training import TrainingDiverged, worker_device

    device = worker_device()
    training, diverged = batched.train_dropping_diverged(
        lambda left: batched.fit_batched(spec, left, device=device), seeds)

    def model(seed: int):
        if seed in diverged:
            raise TrainingDiverged(diverged[seed], seeds=[seed])
        return batched.to_sb3_model(training, training.seeds.index(seed))
    return model


class AgentObjective:
    """Train one agent per seed of the trial with the trial's config and score it on the test case
    (hpo.studies.objectives.score_seeds).

    With a learning-curve pruner (or none), seed k's evaluation at training step s is reported at
    step k * budget_steps + s, so every trial's intermediate values line up for the pruner; with a
    seed-axis pruner only the final score of each seed is reported (at the seed's index).
    With engine batched the seeds are trained first, as one batch (batch_models), and then scored
    in order; a learning curve then has only its last point per seed.
    """

    def __init__(self, definition):
        self.definition, self.problem = definition, definition.problem
        objective = definition.objective
        self.test_case = make_test_case(definition.benchmark, objective.test_case, objective.options)
        self._baseline: TestResult | None = None

    def __call__(self, trial: optuna.Trial) -> float | list[float]:
        from hpo import training

        d, p = self.definition, self.problem
        config = schema.suggest(trial, p.method, searched=p.searched, fixed=p.fixed, algo=p.algo)
        spec = schema.RunSpec(d.benchmark, p.method, p.algo, p.budget_steps, config)
        spend = Spend()
        curve = d.pruner.axis != "seeds" and len(d.objectives) == 1
        seeds = d.seeds_of(trial.user_attrs["seed"])

        def score_trained(k: int, model) -> TestResult:
            spend.train_steps = (k + 1) * p.budget_steps
            score = self._score(model, spec)
            if curve:      # the last point of the seed's learning curve
                trial.report(getattr(score, d.objective.metric), (k + 1) * p.budget_steps)
            return score

        if p.engine == "batched":
            trained = batch_models(spec, seeds)

            def run_seed(k: int, seed: int) -> TestResult:
                return score_trained(k, trained(seed))
        else:
            def run_seed(k: int, seed: int) -> TestResult:
                report = functools.partial(self._report, trial, spec, spend,
                                           offset=k * p.budget_steps) if curve else None
                result = training.train(spec, seed=seed, progress=False, eval_callback=report,
                                        device=training.worker_device(),
                                        eval_every=p.report_every if curve else None)
                return score_trained(k, result.model)

        return score_seeds(trial, d, seeds, run_seed, self.baseline, spend)

    def baseline(self, seed: int) -> TestResult:
        """The baseline PI on the (seed-independent) objective test case, run once per process."""
        if self._baseline is None:
            from envs.registry import get_benchmark
            self._baseline = self.test_case.run(get_benchmark(self.definition.benchmark).baseline())
        return self._baseline

    def _score(self, model, spec: schema.RunSpec) -> TestResult:
        from hpo.evaluation import evaluate_model

        result = evaluate_model(model, spec, self.test_case)
        if not math.isfinite(result.mean_reward):
            raise FloatingPointError(f"non-finite mean reward {result.mean_reward}")
        return result

    def _report(self, trial: optuna.Trial, spec: schema.RunSpec, spend: Spend, model, step: int, *,
                offset: int) -> None:
        result = self._score(model, spec)
        spend.train_steps, spend.eval_steps = offset + step, spend.eval_steps + result.steps
        metric = self.definition.objective.metric
        trial.report(getattr(result, metric), offset + step)
        if trial.should_prune():
            raise optuna.TrialPruned(f"{metric} {getattr(result, metric):.5g} at step {step}")
