"""A study definition (YAML under studies/search/): `StudyDefinition` and its parser.

The file format is documented once, in README.md, section "Study definition files" (every key,
its default and its allowed values; a test parses that example); `parse_definition` checks each.

Seeds: each trial draws its `seeds_per_trial` seeds (distinct) from the pool. An agent trial draws
them with its own seed (every trial trains on other seeds); a pi trial runs the objective test case
once per seed, its episodes re-seeded from the seed (hpo.studies.objectives.reseeded: new loads,
initial states and noise), and every pi trial uses the pool's first seeds, so trials are compared
on the same noise (common random numbers; the Wilcoxon test pairs them exactly). Agent trials
train on different seeds, so the Wilcoxon test pairs seed indices: under the null hypothesis (the
same distribution over seeds) that pairing is as good as any, though noisier than pi's.

A multi-objective study lists its objectives under `objective`: every entry scores the same
test-case runs, so test_case, options, seeds_per_trial, seed_pool, failure and on_diverged are the
first entry's (a later entry may repeat them, not change them); each entry has its own metric,
aggregate and quantile. Directions follow: maximised for the rewards, minimised for rms_error and
failure_rate.

What depends on the method (the keys it owns, its search space, how a trial runs) is the
study's problem (hpo.studies.problem, kinds in hpo.studies.kinds); this module holds what every
study shares.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs.errors import InputError
from hpo.agents import schema
from hpo.common.yamlfile import read_yaml
from hpo.execution import lease
from hpo.studies import kinds
from hpo.studies.parse import check_keys, count, mapping
from hpo.studies.problem import Problem, check_benchmark, make_test_case
from hpo.studies.specs import (
    AGGREGATES,
    FAILURE_AGGREGATES,
    MAX_POOL,
    MAX_SEED,
    MAX_TRIALS,
    MAX_WORKERS,
    METRICS,
    PRUNER_AXES,
    PRUNER_OPTIONS,
    SAMPLERS,
    TRIAL_KEYS,
    FailureSpec,
    ObjectiveSpec,
    PrunerSpec,
    SamplerSpec,
    SeedPool,
    SelectSpec,
)


@dataclass(frozen=True)
class StudyDefinition:
    benchmark: str
    method: str
    problem: Problem
    trials: int = 100
    workers: int = 1
    seed: int = 0
    sampler: SamplerSpec = SamplerSpec()
    pruner: PrunerSpec = PrunerSpec()
    objectives: tuple[ObjectiveSpec, ...] = (ObjectiveSpec(),)
    select: SelectSpec | None = None
    lease: lease.LeasePolicy = lease.LeasePolicy()

    @property
    def objective(self) -> ObjectiveSpec:
        """The first objective: it holds the trial-level settings (TRIAL_KEYS) of every objective."""
        return self.objectives[0]

    @property
    def directions(self) -> tuple[str, ...]:
        return tuple(o.direction for o in self.objectives)

    @property
    def searched(self) -> list[str]:
        return self.problem.searched

    def trial_seed(self, number: int) -> int:
        """The seed of trial `number`: the study's seed plus the number, inside numpy's range."""
        return (self.seed + number) % (MAX_SEED + 1)

    def seeds_of(self, trial_seed: int) -> list[int]:
        """The seeds a trial with seed `trial_seed` evaluates (module docstring, "Seeds")."""
        objective = self.objective
        return objective.seed_pool.draw(objective.seeds_per_trial,
                                        None if self.problem.shared_seeds else trial_seed)

    def with_overrides(self, trials: int | None = None, workers: int | None = None) -> StudyDefinition:
        changes = {"trials": count("--trials", trials, 1, MAX_TRIALS) if trials is not None else self.trials,
                   "workers": count("--workers", workers, 1, MAX_WORKERS) if workers is not None else self.workers}
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The mapping `parse_definition` reads back (what the study stores)."""
        data: dict[str, Any] = {"benchmark": self.benchmark, "method": self.method, **self.problem.to_dict()}
        for key in ("trials", "workers", "seed", "sampler", "pruner", "lease"):
            value = getattr(self, key)
            data[key] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
        options = PRUNER_OPTIONS[self.pruner.name]
        data["pruner"] = {key: value for key, value in data["pruner"].items()
                          if key in ("name", "axis") or key in options}
        entries = [objective_dict(o) for o in self.objectives]
        data["objective"] = entries[0] if len(entries) == 1 else entries
        if self.select is not None:
            data["select"] = {key: value for key, value in dataclasses.asdict(self.select).items() if value is not None}
        return data


def _section(data: dict[str, Any], key: str, where: str = "") -> Any:
    """`data[key]`, {} when the key is absent or null (the defaults). An empty list or string is
    refused: `objective: []` once became the default objective (40x heavier) without a word."""
    value = data.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict) and not value and not isinstance(value, (int, float)):
        name = f"{where}.{key}" if where else key
        raise InputError(f"{name}: {value!r} is empty; omit {key} for its defaults or give its settings")
    return value


def objective_dict(objective: ObjectiveSpec) -> dict[str, Any]:
    data = dataclasses.asdict(objective)
    data["seed_pool"] = objective.seed_pool.text()
    if objective.aggregate != "quantile":
        del data["quantile"]
    if objective.failure is None:
        del data["failure"]
    else:
        data["failure"] = {key: value for key, value in data["failure"].items() if value is not None}
    return data


COMMON_KEYS = ["benchmark", "method", "trials", "workers", "seed", "sampler", "pruner", "objective", "select", "lease"]


def load_definition(path: str | Path) -> StudyDefinition:
    """Read and validate a study definition file; InputError names the file and the field."""
    path = Path(path)
    try:
        return parse_definition(read_yaml(path))
    except InputError as exc:
        message = str(exc)
        raise InputError(message if message.startswith(f"{path}:") else f"{path}: {message}") from None


def parse_definition(data: Any) -> StudyDefinition:
    """A StudyDefinition from its mapping (a YAML file's content or `to_dict()`)."""
    if not isinstance(data, dict):
        raise InputError("a study definition is a mapping with keys " + ", ".join(COMMON_KEYS))
    for key in ("benchmark", "method"):
        if key not in data:
            raise InputError(f"missing field {key!r}")
    benchmark = check_benchmark(data["benchmark"])
    method = schema.check_choice("method", data["method"], kinds.METHODS)
    kind = kinds.kind_of(method)
    check_keys(data, COMMON_KEYS[:2] + kind.KEYS + COMMON_KEYS[2:])
    problem = kind.parse(data, benchmark, method)
    seed = count("seed", data.get("seed", StudyDefinition.seed), 0, MAX_SEED)
    objectives = _parse_objectives(_section(data, "objective"), benchmark, seed)
    for objective in objectives:
        problem.check_objective(objective)
    pruner = _parse_pruner(_section(data, "pruner"))
    _check_pruner(pruner, objectives)
    problem.check_pruner(pruner)
    sampler = _parse_sampler(_section(data, "sampler"))
    if sampler.name == "cmaes" and len(objectives) > 1:
        raise InputError("sampler.name = cmaes optimises one objective; use tpe, random or gp")
    return StudyDefinition(
        benchmark=benchmark, method=method, problem=problem,
        trials=count("trials", data.get("trials", StudyDefinition.trials), 1, MAX_TRIALS),
        workers=count("workers", data.get("workers", StudyDefinition.workers), 1, MAX_WORKERS),
        seed=seed, sampler=sampler, pruner=pruner, objectives=objectives,
        select=_parse_select(data.get("select"), len(objectives)), lease=_parse_lease(_section(data, "lease")))


def _parse_sampler(data: Any) -> SamplerSpec:
    data = mapping("sampler", data)
    check_keys(data, SamplerSpec, "sampler.")
    name = schema.check_choice("sampler.name", data.get("name", SamplerSpec.name), SAMPLERS)
    if name == "cmaes":
        try:
            import cmaes  # noqa: F401  (optuna's CmaEsSampler needs it)
        except ImportError:
            raise InputError("sampler.name = cmaes needs the 'cmaes' package (pip install cmaes)") from None
    return SamplerSpec(name, count("sampler.startup_trials", data.get("startup_trials", SamplerSpec.startup_trials), 0))


def _parse_pruner(data: Any) -> PrunerSpec:
    data = mapping("pruner", data)
    check_keys(data, PrunerSpec, "pruner.")
    name = schema.check_choice("pruner.name", data.get("name", PrunerSpec.name), tuple(PRUNER_OPTIONS))
    for key in data:
        if key not in ("name", "axis") and key not in PRUNER_OPTIONS[name]:
            raise InputError(f"pruner.{key}: not an option of pruner {name}"
                             + (f" (options: {', '.join(PRUNER_OPTIONS[name])})" if PRUNER_OPTIONS[name] else ""))
    axis = PRUNER_AXES[name]
    if data.get("axis", axis) != axis:
        raise InputError(f"pruner.axis = {data['axis']!r}: pruner {name} prunes on "
                         + (f"{axis}" if axis else "nothing") + "; one pruner prunes one axis "
                         "(wilcoxon: seeds; median, successive_halving: training_steps)")
    minimum = {"startup_trials": 0, "warmup_evaluations": 0, "min_evaluations": 1, "reduction_factor": 2,
               "n_startup_steps": 1}
    options = {key: count(f"pruner.{key}", data[key], minimum[key]) for key in PRUNER_OPTIONS[name]
               if key in data and key != "p_threshold"}
    if "p_threshold" in data:
        options["p_threshold"] = _fraction("pruner.p_threshold", data["p_threshold"])
    return PrunerSpec(name, **options, axis=axis)


def _check_pruner(pruner: PrunerSpec, objectives: tuple[ObjectiveSpec, ...]) -> None:
    if pruner.name == "none":
        return
    if len(objectives) > 1:
        raise InputError(f"pruner.name = {pruner.name}: a multi-objective study cannot prune (optuna's "
                         "intermediate values are single-objective); use none")
    objective = objectives[0]
    if pruner.axis == "seeds" and objective.seeds_per_trial < 2:
        raise InputError("pruner.name = wilcoxon prunes across seeds: needs objective.seeds_per_trial >= 2")
    if objective.aggregate == "failure_rate":
        raise InputError(f"pruner.name = {pruner.name} compares the metric, which a failure_rate objective "
                         "does not optimise; use another aggregate, or pruner none")


def _fraction(name: str, value: Any) -> float:
    number = schema.parse_number(name, value)
    if not 0 < number < 1:
        raise InputError(f"{name} = {value!r} must be in (0, 1)")
    return number


def _parse_seed_pool(value: Any, study_seed: int) -> SeedPool:
    if value is None:
        return SeedPool.default(study_seed)
    low, sep, high = str(value).partition("-")
    try:
        pool = SeedPool(int(low), int(high))
    except ValueError:
        raise InputError(f"objective.seed_pool = {value!r}: expected a range of seeds like 0-999") from None
    if not sep or not 0 <= pool.low <= pool.high <= MAX_SEED or pool.size > MAX_POOL:
        raise InputError(f"objective.seed_pool = {value!r}: expected low-high with 0 <= low <= high <= {MAX_SEED} "
                         f"and at most {MAX_POOL} seeds")
    return pool


def _parse_failure(data: Any) -> FailureSpec | None:
    if data is None:
        return None
    data = mapping("objective.failure", data)
    check_keys(data, FailureSpec, "objective.failure.")
    if len(data) != 1:
        raise InputError("objective.failure: give exactly one of baseline_factor (worse than the baseline PI "
                         "times it) or threshold (worse than it)")
    if "baseline_factor" in data:
        factor = schema.parse_number("objective.failure.baseline_factor", data["baseline_factor"])
        if factor <= 0:
            raise InputError(f"objective.failure.baseline_factor = {factor:g} must be > 0")
        return FailureSpec(baseline_factor=factor)
    return FailureSpec(threshold=schema.parse_number("objective.failure.threshold", data["threshold"]))


def _parse_objectives(data: Any, benchmark: str, study_seed: int) -> tuple[ObjectiveSpec, ...]:
    if not isinstance(data, list):
        return (_parse_objective(data, benchmark, study_seed, "objective"),)
    if not data:
        raise InputError("objective: an empty list; give one objective or more")
    first = mapping("objective[0]", data[0])
    objectives = [_parse_objective(first, benchmark, study_seed, "objective[0]")]
    for i, entry in enumerate(data[1:], start=1):
        entry = mapping(f"objective[{i}]", entry)
        for key in TRIAL_KEYS:
            if key in entry and entry[key] != first.get(key):
                raise InputError(f"objective[{i}].{key}: every objective scores the same runs of a trial; "
                                 f"give {key} once, in objective[0]")
        objectives.append(_parse_objective({**{k: first[k] for k in TRIAL_KEYS if k in first}, **entry},
                                           benchmark, study_seed, f"objective[{i}]"))
        if objectives[i].aggregate in FAILURE_AGGREGATES and objectives[i].metric != objectives[0].metric:
            raise InputError(f"objective[{i}].aggregate = {objectives[i].aggregate}: failures are judged on "
                             f"objective[0]'s metric ({objectives[0].metric}); use that metric here")
    return tuple(objectives)


def _parse_objective(data: Any, benchmark: str, study_seed: int, name: str) -> ObjectiveSpec:
    data = mapping(name, data)
    check_keys(data, ObjectiveSpec, f"{name}.")
    aggregate = schema.check_choice(f"{name}.aggregate", data.get("aggregate", "mean"), AGGREGATES)
    if "quantile" in data and aggregate != "quantile":
        raise InputError(f"{name}.quantile: only used by aggregate quantile")
    spec = ObjectiveSpec(
        test_case=str(data.get("test_case", ObjectiveSpec.test_case)),
        options=mapping(f"{name}.options", _section(data, "options", name)),
        seeds_per_trial=count(f"{name}.seeds_per_trial", data.get("seeds_per_trial", 1), 1, 1000),
        seed_pool=_parse_seed_pool(data.get("seed_pool"), study_seed),
        metric=schema.check_choice(f"{name}.metric", data.get("metric", "mean_reward"), tuple(METRICS)),
        aggregate=aggregate,
        quantile=_fraction(f"{name}.quantile", data["quantile"]) if "quantile" in data else ObjectiveSpec.quantile,
        failure=_parse_failure(data.get("failure")),
        on_diverged=schema.check_choice(f"{name}.on_diverged", data.get("on_diverged", "prune"), ("prune", "fail")))
    if spec.seeds_per_trial > spec.seed_pool.size:
        raise InputError(f"{name}.seeds_per_trial = {spec.seeds_per_trial} exceeds the {spec.seed_pool.size} seeds "
                         f"of seed_pool {spec.seed_pool.text()}")
    if aggregate in FAILURE_AGGREGATES and spec.failure is None:
        raise InputError(f"{name}.aggregate = {aggregate} needs {name}.failure ({{baseline_factor: 2.0}} or "
                         "{threshold: x}): when a seed counts as failed")
    make_test_case(benchmark, spec.test_case, spec.options)   # its name and options are checked here
    return spec


def _parse_select(data: Any, objectives: int) -> SelectSpec | None:
    if data is None:
        if objectives > 1:
            raise InputError("select: a multi-objective study needs a selection rule for `best`: "
                             "{objective: 0} (the best on objective 0 among the Pareto front) or {weights: [..]}")
        return None
    data = mapping("select", data)
    check_keys(data, SelectSpec, "select.")
    if len(data) != 1:
        raise InputError("select: give exactly one of objective (an index) or weights (one per objective)")
    if "objective" in data:
        return SelectSpec(objective=count("select.objective", data["objective"], 0, objectives - 1))
    weights = data["weights"]
    if not isinstance(weights, (list, tuple)) or len(weights) != objectives:
        raise InputError(f"select.weights: expected a list of {objectives} numbers, one per objective")
    parsed = tuple(schema.parse_number(f"select.weights[{i}]", w) for i, w in enumerate(weights))
    if any(w < 0 for w in parsed) or not any(parsed):
        raise InputError("select.weights: each weight >= 0, not all 0 (minimised objectives are negated)")
    return SelectSpec(objective=None, weights=parsed)


def _parse_lease(data: Any) -> lease.LeasePolicy:
    data = mapping("lease", data)
    check_keys(data, lease.LeasePolicy, "lease.")
    defaults = lease.LeasePolicy()
    policy = lease.LeasePolicy(
        heartbeat_s=count("lease.heartbeat_s", data.get("heartbeat_s", defaults.heartbeat_s), 1),
        grace_s=count("lease.grace_s", data.get("grace_s", defaults.grace_s), 1),
        max_retries=count("lease.max_retries", data.get("max_retries", defaults.max_retries), 0))
    if policy.grace_s <= policy.heartbeat_s:
        raise InputError(f"lease.grace_s = {policy.grace_s} must exceed lease.heartbeat_s = {policy.heartbeat_s}")
    return policy
