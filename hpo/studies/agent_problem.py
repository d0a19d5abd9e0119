"""Agent studies (method sec-ddpg / ddpg): a trial trains `seeds_per_trial` agents with the
hyperparameters the sampler draws from the schema's table and scores them on the objective.

`engine: batched` trains a trial's seeds as one batch (hpo.agents.batched), then scores each seed as
the sb3 engine does. The batch ends together, so nothing is reported before every seed is
trained: learning-curve points within training (`evaluations` > 1) and the Wilcoxon pruner
(which stops drawing seeds) are refused with it.

`engine: population` trains `population` trials at once, every seed of each, as one population
(hpo.agents.batched.population: members of different configurations, each the agent it is
alone, bit for bit), then scores and tells each trial on its own (hpo.studies.population_objective).
A worker asks the sampler for that many trials at a time (queued ones first); they share one
budget and no learning curve is reported before the end, so the members of a population finish
together and the next population starts full. The same refusals as batched apply."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import optuna

from envs.errors import InputError
from hpo.agents import schema, search
from hpo.studies.parse import count, mapping
from hpo.studies.problem import Problem

STUDY_ENGINES = schema.POPULATION_ENGINES
DEFAULT_POPULATION = 8
MAX_POPULATION = 1024


@dataclass(frozen=True)
class AgentProblem(Problem):
    KEYS: ClassVar[list[str]] = ["algo", "engine", "population", "budget_steps", "evaluations", "search", "fixed"]

    method: str
    algo: str
    budget_steps: int
    evaluations: int = 1
    search: Any = "all"             # "all" (the paper's table) or a list of schema fields
    fixed: dict[str, Any] = field(default_factory=dict)
    engine: str = "sb3"             # STUDY_ENGINES
    population: int = 1             # trials per population (engine population)

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> AgentProblem:
        algo = schema.check_choice("algo", data.get("algo", "ddpg"), schema.ALGOS)
        if "budget_steps" not in data:
            raise InputError("missing field 'budget_steps' (training steps per trial)")
        budget = count("budget_steps", data["budget_steps"], 1, 10**10)
        evaluations = count("evaluations", data.get("evaluations", 1), 1)
        if evaluations > budget:
            raise InputError(f"evaluations = {evaluations} must be in [1, budget_steps = {budget}]")
        engine = schema.check_choice("engine", data.get("engine", "sb3"), STUDY_ENGINES)
        if engine != "sb3":
            schema.check_batched_supported(benchmark, algo)
            if evaluations > 1:
                raise InputError(f"evaluations = {evaluations}: engine {engine} trains to the end without "
                                 "intermediate evaluations; use evaluations 1 or engine sb3")
        if "population" in data and engine != "population":
            raise InputError(f"population: a setting of engine population (this study's engine is {engine})")
        population = count("population", data.get("population", DEFAULT_POPULATION), 1, MAX_POPULATION) \
            if engine == "population" else 1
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
        problem = cls(method, algo, budget, evaluations, search, fixed, engine, population)
        if not problem.searched:
            raise InputError("search: empty search space (every searched field is fixed)")
        _check_bound_pairs(problem.searched, fixed, method, algo)
        return problem

    @property
    def searched(self) -> list[str]:
        names = search.search_fields(self.method, self.algo) if self.search == "all" else list(self.search)
        return [name for name in names if name not in self.fixed]

    @property
    def report_every(self) -> int:
        return max(1, self.budget_steps // self.evaluations)

    def to_dict(self) -> dict[str, Any]:
        data = {"algo": self.algo, "budget_steps": self.budget_steps, "evaluations": self.evaluations,
                "search": self.search, "fixed": self.fixed, "engine": self.engine}
        return {**data, "population": self.population} if self.engine == "population" else data

    def problem_signature(self) -> dict[str, Any]:
        signature = {"algo": self.algo, "budget_steps": self.budget_steps, "evaluations": self.evaluations}
        # the engine only where it is not the default, so studies made before the key keep their fingerprint
        return signature if self.engine == "sb3" else {**signature, "engine": self.engine}

    def check_pruner(self, pruner) -> None:
        if self.engine != "sb3" and pruner.axis == "seeds":
            raise InputError(f"pruner.name = {pruner.name} stops a trial between seeds, but engine {self.engine} "
                             "trains a trial's seeds at once; use another pruner or engine sb3")

    def search_signature(self) -> dict[str, str]:
        return {name: f"{schema.FIELDS[name].kind} {schema.FIELDS[name].range_text()}" for name in self.searched}

    def objective(self, definition, device: str = "cpu"):
        if self.engine == "population":
            from hpo.studies.population_objective import PopulationObjective  # torch and SB3: where trials run
            return PopulationObjective(definition, device)
        from hpo.studies.agent_objective import AgentObjective  # torch and SB3: only where trials run
        return AgentObjective(definition, device)

    def paper_params(self, definition) -> dict[str, Any]:
        """The paper's best configuration as the study's trial params."""
        return search.paper_params(definition.benchmark, self.method, self.searched, self.algo)

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """The schema config (every field) of `trial`: lr_decay_duration and final_lr_ratio in its
        params become lr_decay_end and final_learning_rate (hpo.agents.search.DERIVED)."""
        return search.config_from_params(trial.params, self.method, self.fixed, self.algo)

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """A run file (hpo.agents.schema) that `sec-hpo train --config` and sweeps read; its `seed` is the
        trial's first training seed, so that training it again reproduces the trial."""
        seeds = trial.user_attrs.get("seeds") or [trial.user_attrs["seed"]]
        return {"benchmark": definition.benchmark, "method": self.method, "algo": self.algo,
                "steps": self.budget_steps, "seed": int(seeds[0]), "config": dict(self.trial_config(trial))}


# (field, its bound, which side): final_learning_rate <= learning_rate, lr_decay_end >= lr_decay_start
_BOUND_PAIRS = (("final_learning_rate", "learning_rate", "low"), ("lr_decay_end", "lr_decay_start", "high"))


def _check_bound_pairs(searched: list[str], fixed: dict[str, Any], method: str, algo: str) -> None:
    """Refuse a search whose trials could not all be valid: a bound searched while the field it
    bounds is not (searched together, the field is searched relative to its bound)."""
    for name, bound, side in _BOUND_PAIRS:
        if bound not in searched or name in searched:
            continue
        value = schema.field_for(name, method, algo).check(fixed[name]) if name in fixed \
            else schema.field_for(name, method, algo).default
        f = schema.field_for(bound, method, algo)
        reach = f.low if side == "low" else f.high
        if (value > reach) if side == "low" else (value < reach):
            where = "fixed" if name in fixed else "the default"
            direction, relation = ("down", "at most") if side == "low" else ("up", "at least")
            raise InputError(f"search: {bound} is searched {direction} to {reach:g}, but {name} stays {value:g} "
                             f"({where}) and must be {relation} {bound}: search {name} too, or fix it at {reach:g}")

