"""What a worker of an `engine: population` agent study runs (hpo.studies.agent_problem): several
trials at once, every seed of each one member of one population (hpo.agents.batched.population),
then each trial scored and told on its own, as the batched engine scores a trial's seeds.

A member computes what it computes alone, bit for bit, whatever its batchmates, so a trial's
value does not depend on which trials shared its population. A diverged member is left out and
the others trained again (hpo.agents.batched.population_training.fit_population_dropping_diverged);
its seed then counts as diverged for its trial, as with the other engines.
"""
from __future__ import annotations

import optuna

from envs.testcases import TestResult
from hpo.agents import schema
from hpo.agents.batched.population import Member
from hpo.agents.batched.population_training import fit_population_dropping_diverged, member_model
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.search import suggest
from hpo.execution.workers import BatchObjective
from hpo.studies.agent_objective import AgentObjective
from hpo.studies.objectives import Spend, score_seeds

POPULATION_ATTR = "population"   # trial user attr: how full its population's updates were (PopulationTraining.stats)


class PopulationObjective(BatchObjective):
    """Train the trials' seeds as one population and return each trial's value (an
    optuna.TrialPruned for a trial its pruner stopped while its seeds were scored)."""

    asks_new = True          # hpo.execution.workers.run_trials asks the sampler for new trials too

    def __init__(self, definition, device: str = "cpu"):
        self.definition, self.problem, self.device = definition, definition.problem, device
        self.batch_size = definition.problem.population
        self.agent = AgentObjective(definition, device)     # scoring and the baseline, as one trial's

    def group(self, trial: optuna.trial.FrozenTrial) -> int:
        return 0             # any trials of the study share a population

    def __call__(self, trials: list[optuna.Trial]) -> list[float | list[float] | optuna.TrialPruned]:
        d, p = self.definition, self.problem
        plans = []
        for trial in trials:
            config = suggest(trial, p.method, searched=p.searched, fixed=p.fixed, algo=p.algo)
            plans.append((schema.RunSpec(d.benchmark, p.method, p.algo, p.budget_steps, config),
                          d.seeds_of(trial.user_attrs["seed"])))
        members = [Member(spec, seed) for spec, seeds in plans for seed in seeds]
        training, kept, diverged = fit_population_dropping_diverged(members, self.device)
        slot_of = {index: slot for slot, index in enumerate(kept)}
        if training is not None:
            for trial in trials:
                trial.set_user_attr(POPULATION_ATTR, training.stats())
        values, first = [], 0
        for trial, (spec, seeds) in zip(trials, plans):
            values.append(self._score_trial(trial, spec, seeds, first, training, slot_of, diverged))
            first += len(seeds)
        return values

    def _score_trial(self, trial: optuna.Trial, spec: schema.RunSpec, seeds: list[int], first: int, training,
                     slot_of: dict[int, int], diverged: dict[int, str]):
        spend = Spend()

        def run_seed(k: int, seed: int) -> TestResult:
            if first + k in diverged:
                raise TrainingDiverged(diverged[first + k], seeds=[seed])
            return self.agent.score_trained(trial, spec, spend, k, member_model(training, slot_of[first + k]))

        try:
            return score_seeds(trial, self.definition, seeds, run_seed, self.agent.baseline, spend)
        except optuna.TrialPruned as exc:
            return exc
