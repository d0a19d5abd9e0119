"""A study definition (YAML under studies/search/), its fingerprint and provenance.

The file format is documented once, in README.md, section "Study definition files" (every key,
its default and its allowed values); `parse_definition` checks each of them.

What depends on the method (the keys it owns, its search space, how a trial runs) is the
study's problem (hpo.studies.problems); this module holds what every study shares.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna

from envs.errors import InputError
from hpo import lease, schema
from hpo.studies import problems
from hpo.studies.parse import check_keys, count, mapping

SAMPLERS = ("tpe", "random", "cmaes", "gp")
PRUNER_OPTIONS = {"none": (), "median": ("startup_trials", "warmup_evaluations"),
                  "successive_halving": ("min_evaluations", "reduction_factor")}
MAX_SEED = 2**32 - 1         # numpy's seed range; trial seeds wrap around inside it
MAX_TRIALS = 10_000_000
MAX_WORKERS = 4096
# objective options every benchmark's test cases count with; checked here so that a bad count is
# refused when the file is read, before the study exists
COUNT_OPTIONS = ("episodes", "episode_steps")
MAX_OPTION_COUNT = 10**9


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


@dataclass(frozen=True)
class ObjectiveSpec:
    test_case: str = "hpo"
    options: dict[str, Any] = field(default_factory=dict)
    seeds_per_trial: int = 1
    aggregate: str = "mean"
    on_diverged: str = "prune"


@dataclass(frozen=True)
class StudyDefinition:
    benchmark: str
    method: str
    problem: problems.Problem
    trials: int = 100
    workers: int = 1
    seed: int = 0
    sampler: SamplerSpec = SamplerSpec()
    pruner: PrunerSpec = PrunerSpec()
    objective: ObjectiveSpec = ObjectiveSpec()
    lease: lease.LeasePolicy = lease.LeasePolicy()

    @property
    def searched(self) -> list[str]:
        return self.problem.searched

    def trial_seed(self, number: int) -> int:
        """The seed of trial `number`: the study's seed plus the number, inside numpy's range."""
        return (self.seed + number) % (MAX_SEED + 1)

    def with_overrides(self, trials: int | None = None, workers: int | None = None) -> StudyDefinition:
        changes = {"trials": count("--trials", trials, 1, MAX_TRIALS) if trials is not None else self.trials,
                   "workers": count("--workers", workers, 1, MAX_WORKERS) if workers is not None else self.workers}
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The mapping `parse_definition` reads back (what the study stores)."""
        data: dict[str, Any] = {"benchmark": self.benchmark, "method": self.method, **self.problem.to_dict()}
        for key in ("trials", "workers", "seed", "sampler", "pruner", "objective", "lease"):
            value = getattr(self, key)
            data[key] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
        options = PRUNER_OPTIONS[self.pruner.name]
        data["pruner"] = {key: value for key, value in data["pruner"].items() if key == "name" or key in options}
        return data


COMMON_KEYS = ["benchmark", "method", "trials", "workers", "seed", "sampler", "pruner", "objective", "lease"]


def load_definition(path: str | Path) -> StudyDefinition:
    """Read and validate a study definition file; InputError names the file and the field."""
    from hpo.yamlfile import read_yaml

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
    benchmark = problems.check_benchmark(data["benchmark"])
    method = schema.check_choice("method", data["method"], problems.METHODS)
    kind = problems.kind_of(method)
    check_keys(data, COMMON_KEYS[:2] + kind.KEYS + COMMON_KEYS[2:])
    problem = kind.parse(data, benchmark, method)
    objective = _parse_objective(data.get("objective") or {}, benchmark)
    problem.check_objective(objective)
    pruner = _parse_pruner(data.get("pruner") or {})
    problem.check_pruner(pruner)
    return StudyDefinition(
        benchmark=benchmark, method=method, problem=problem,
        trials=count("trials", data.get("trials", StudyDefinition.trials), 1, MAX_TRIALS),
        workers=count("workers", data.get("workers", StudyDefinition.workers), 1, MAX_WORKERS),
        seed=count("seed", data.get("seed", StudyDefinition.seed), 0, MAX_SEED),
        sampler=_parse_sampler(data.get("sampler") or {}),
        pruner=pruner, objective=objective, lease=_parse_lease(data.get("lease") or {}))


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
        if key != "name" and key not in PRUNER_OPTIONS[name]:
            raise InputError(f"pruner.{key}: not an option of pruner {name}"
                             + (f" (options: {', '.join(PRUNER_OPTIONS[name])})" if PRUNER_OPTIONS[name] else ""))
    minimum = {"startup_trials": 0, "warmup_evaluations": 0, "min_evaluations": 1, "reduction_factor": 2}
    options = {key: count(f"pruner.{key}", data[key], minimum[key]) for key in PRUNER_OPTIONS[name] if key in data}
    return PrunerSpec(name, **options)


def _parse_objective(data: Any, benchmark: str) -> ObjectiveSpec:
    data = mapping("objective", data)
    check_keys(data, ObjectiveSpec, "objective.")
    spec = ObjectiveSpec(
        test_case=str(data.get("test_case", ObjectiveSpec.test_case)),
        options=mapping("objective.options", data.get("options") or {}),
        seeds_per_trial=count("objective.seeds_per_trial", data.get("seeds_per_trial", 1), 1, 1000),
        aggregate=schema.check_choice("objective.aggregate", data.get("aggregate", "mean"), ("mean", "median")),
        on_diverged=schema.check_choice("objective.on_diverged", data.get("on_diverged", "prune"), ("prune", "fail")))
    for key in COUNT_OPTIONS:
        if key in spec.options:
            count(f"objective.options.{key}", spec.options[key], 1, MAX_OPTION_COUNT)
    problems.make_test_case(benchmark, spec.test_case, spec.options)   # its name and options are checked here
    return spec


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


# --- fingerprint and provenance -------------------------------------------------------------------

def fingerprint_parts(definition: StudyDefinition) -> dict[str, Any]:
    """What a trial's value depends on; sampler, pruner, budget, workers and lease may change."""
    d = definition
    return {"problem": {"benchmark": d.benchmark, "method": d.method, **d.problem.problem_signature()},
            "search space": d.problem.search_signature(),
            "fixed values": d.problem.fixed,
            "objective": dataclasses.asdict(d.objective)}


def fingerprint(definition: StudyDefinition) -> str:
    text = json.dumps(fingerprint_parts(definition), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def describe_changes(before: dict[str, Any], after: dict[str, Any]) -> str:
    """'search space (+gamma, -tau, voltage_ki [1, 500] -> [1, 2000])' and the like."""
    changed = []
    for part in after:
        old, new = before.get(part, {}), after[part]
        if old == new:
            continue
        if part == "search space":
            details = [f"+{k}" for k in new if k not in old] + [f"-{k}" for k in old if k not in new]
            details += [f"{k} {old[k]} -> {new[k]}" for k in new if k in old and old[k] != new[k]]
            changed.append(f"search space ({', '.join(details)})")
        else:
            keys = sorted({k for k in {*old, *new} if old.get(k) != new.get(k)})
            changed.append(f"{part} ({', '.join(keys)})")
    return "; ".join(changed)


def provenance() -> dict[str, Any]:
    from hpo.runs import git_revision, package_versions
    return {"versions": package_versions(), "git_revision": git_revision()}


# --- samplers and pruners -----------------------------------------------------------------------------

def make_sampler(spec: SamplerSpec, seed: int) -> optuna.samplers.BaseSampler:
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
    """The pruner over the problem's intermediate values (their steps: `problem.report_every`)."""
    spec, every = definition.pruner, definition.problem.report_every
    if spec.name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=spec.startup_trials,
                                           n_warmup_steps=spec.warmup_evaluations * every)
    if spec.name == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=spec.min_evaluations * every,
                                                      reduction_factor=spec.reduction_factor)
    return optuna.pruners.NopPruner()
