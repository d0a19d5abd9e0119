"""What an agent study's trial runs (hpo.studies.agent_problem.AgentProblem.objective): train
one agent per seed with the trial's hyperparameters and score it on the objective test case."""
from __future__ import annotations

import functools
import math

import optuna

from envs.registry import get_benchmark
from envs.testcases import TestResult
from hpo.agents import schema, training
from hpo.agents.batched import training as batched_training
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.evaluation import evaluate_model
from hpo.agents.search import suggest
from hpo.studies.objectives import Spend, score_seeds
from hpo.studies.problem import make_test_case


def batch_models(spec: schema.RunSpec, seeds: list[int], device: str):
    """Train `seeds` of `spec` as one batch (hpo.agents.batched); returns model(seed), the seed's SB3
    model, which raises the seed's TrainingDiverged where it diverged (as hpo.agents.training.train
    would have)."""
    training, diverged = batched_training.train_dropping_diverged(
        lambda left: batched_training.fit_batched(spec, left, device=device), seeds)

    def model(seed: int):
        if seed in diverged:
            raise TrainingDiverged(diverged[seed], seeds=[seed])
        return batched_training.to_sb3_model(training, training.seeds.index(seed))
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

    def __init__(self, definition, device: str = "cpu"):
        self.definition, self.problem, self.device = definition, definition.problem, device
        objective = definition.objective
        self.test_case = make_test_case(definition.benchmark, objective.test_case, objective.options)
        self._baseline: TestResult | None = None

    def __call__(self, trial: optuna.Trial) -> float | list[float]:
        d, p = self.definition, self.problem
        config = suggest(trial, p.method, searched=p.searched, fixed=p.fixed, algo=p.algo)
        spec = schema.RunSpec(d.benchmark, p.method, p.algo, p.budget_steps, config)
        spend = Spend()
        curve = d.pruner.axis != "seeds" and len(d.objectives) == 1
        seeds = d.seeds_of(trial.user_attrs["seed"])

        def score_trained(k: int, model) -> TestResult:
            return self.score_trained(trial, spec, spend, k, model)

        if p.engine == "batched":
            trained = batch_models(spec, seeds, self.device)

            def run_seed(k: int, seed: int) -> TestResult:
                return score_trained(k, trained(seed))
        else:
            def run_seed(k: int, seed: int) -> TestResult:
                report = functools.partial(self._report, trial, spec, spend,
                                           offset=k * p.budget_steps) if curve else None
                result = training.train(spec, seed=seed, progress=False, eval_callback=report,
                                        device=self.device,
                                        eval_every=p.report_every if curve else None)
                return score_trained(k, result.model)

        return score_seeds(trial, d, seeds, run_seed, self.baseline, spend)

    def baseline(self, seed: int) -> TestResult:
        """The baseline PI on the (seed-independent) objective test case, run once per process."""
        if self._baseline is None:
            self._baseline = self.test_case.run(get_benchmark(self.definition.benchmark).baseline())
        return self._baseline

    def score_trained(self, trial: optuna.Trial, spec: schema.RunSpec, spend: Spend, k: int, model) -> TestResult:
        """Seed k's score once trained (its budget spent), reported as the last point of its
        learning curve where the study has one (a training-steps pruner, one objective)."""
        d = self.definition
        spend.train_steps = (k + 1) * spec.steps
        score = self.score(model, spec)
        if d.pruner.axis != "seeds" and len(d.objectives) == 1:
            trial.report(getattr(score, d.objective.metric), (k + 1) * spec.steps)
        return score

    def score(self, model, spec: schema.RunSpec) -> TestResult:
        """The objective test case's result of `model` (FloatingPointError where it is not finite)."""
        result = evaluate_model(model, spec, self.test_case)
        if not math.isfinite(result.mean_reward):
            raise FloatingPointError(f"non-finite mean reward {result.mean_reward}")
        return result

    def _report(self, trial: optuna.Trial, spec: schema.RunSpec, spend: Spend, model, step: int, *,
                offset: int) -> None:
        result = self.score(model, spec)
        spend.train_steps, spend.eval_steps = offset + step, spend.eval_steps + result.steps
        metric = self.definition.objective.metric
        trial.report(getattr(result, metric), offset + step)
        if trial.should_prune():
            raise optuna.TrialPruned(f"{metric} {getattr(result, metric):.5g} at step {step}")
