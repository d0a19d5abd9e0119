"""Optuna studies: the definition (YAML under studies/), its fingerprint, the objectives, and
the launch / resume / status / export / best API behind `sec-hpo study`.

A study definition file (every key but benchmark, method and, for agents, budget_steps optional):

    benchmark: grid          # grid | drive
    method: sec-ddpg         # sec-ddpg | ddpg (agents, hpo.schema) | pi (the grid's cascade PI)
    algo: ddpg               # agents: ddpg | td3 | sac
    budget_steps: 500000     # agents: training steps per trial (the schema's budget N)
    evaluations: 5           # agents: evaluations per seed, the last at the end of training;
                             #   the earlier ones are the intermediate values pruners see
    trials: 100              # the budget: finished (COMPLETE or PRUNED) trials to reach
    workers: 2               # worker processes
    seed: 0                  # sampler and trial seeds derive from it
    search: all              # agents: all (the paper's table, hpo.schema) or a list of fields;
                             # pi: {gain: {low: .., high: .., log: false}} per searched gain
    fixed: {}                # fields held at a value (schema fields / envs.grid.pi.GridPIGains fields)
    sampler: {name: tpe, startup_trials: 10}          # tpe | random | cmaes | gp
    pruner: {name: none}     # none | median (startup_trials, warmup_evaluations)
                             #   | successive_halving (min_evaluations, reduction_factor)
    objective:
      test_case: hpo         # a test case of the benchmark (envs.registry), SPEC section 5
      options: {}            # its options, e.g. {episodes: 10, episode_steps: 1000}
      seeds_per_trial: 1     # agents: seeds trained per trial, aggregated
      aggregate: mean        # mean | median over the seeds
      on_diverged: prune     # prune | fail: what a NaN/inf run becomes (reason: user attr "diverged")
    lease: {heartbeat_s: 10, grace_s: 60, max_retries: 3}     # hpo.lease

The study stores the definition, a fingerprint of what its trials' values depend on (the
problem, search space, fixed values and objective), the package versions and the git revision.
Trials are maximised (rewards are negative); each one's seed is a user attr.
"""
from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import itertools
import json
import logging
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import optuna
import yaml
from optuna.trial import FrozenTrial, TrialState

from envs.errors import InputError
from envs.registry import benchmark_names
from hpo import lease, schema, storage
from hpo import workers as worker_pool

log = logging.getLogger(__name__)

METHODS = (*schema.METHODS, "pi")
PI_GAINS = ("voltage_kp", "voltage_ki", "current_kp", "current_ki")
AGENT_ONLY_KEYS = ("algo", "budget_steps", "evaluations")
SAMPLERS = ("tpe", "random", "cmaes", "gp")
PRUNER_OPTIONS = {"none": (), "median": ("startup_trials", "warmup_evaluations"),
                  "successive_halving": ("min_evaluations", "reduction_factor")}


# --- the definition ------------------------------------------------------------------------------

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
class GainRange:
    low: float
    high: float
    log: bool = False


@dataclass(frozen=True)
class StudyDefinition:
    benchmark: str
    method: str
    algo: str | None = None
    budget_steps: int | None = None
    evaluations: int | None = None
    trials: int = 100
    workers: int = 1
    seed: int = 0
    search: Any = "all"             # agents: "all" or a list of schema fields; pi: {gain: GainRange}
    fixed: dict[str, Any] = field(default_factory=dict)
    sampler: SamplerSpec = SamplerSpec()
    pruner: PrunerSpec = PrunerSpec()
    objective: ObjectiveSpec = ObjectiveSpec()
    lease: lease.LeasePolicy = lease.LeasePolicy()

    @property
    def is_agent(self) -> bool:
        return self.method != "pi"

    @property
    def searched(self) -> list[str]:
        """The searched fields (agents) or gains (pi), in table order."""
        if not self.is_agent:
            return list(self.search)
        names = schema.search_fields(self.method, self.algo) if self.search == "all" else list(self.search)
        return [name for name in names if name not in self.fixed]

    @property
    def eval_every(self) -> int:
        return max(1, self.budget_steps // self.evaluations)

    def with_overrides(self, trials: int | None = None, workers: int | None = None) -> StudyDefinition:
        changes = {"trials": _count("--trials", trials, 1) if trials is not None else self.trials,
                   "workers": _count("--workers", workers, 1) if workers is not None else self.workers}
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The mapping `parse_definition` reads back (what the study stores)."""
        data = {key: value for key, value in dataclasses.asdict(self).items() if value is not None}
        options = PRUNER_OPTIONS[self.pruner.name]
        data["pruner"] = {key: value for key, value in data["pruner"].items() if key == "name" or key in options}
        return data


def load_definition(path: str | Path) -> StudyDefinition:
    """Read and validate a study definition file; InputError names the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "no such file", str(path))
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}: not valid YAML{where} ({getattr(exc, 'problem', None) or type(exc).__name__})") \
            from None
    try:
        return parse_definition(data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def parse_definition(data: Any) -> StudyDefinition:
    """A StudyDefinition from its mapping (a YAML file's content or `to_dict()`)."""
    if not isinstance(data, dict):
        raise InputError("a study definition is a mapping with keys "
                         + ", ".join(f.name for f in dataclasses.fields(StudyDefinition)))
    _check_keys(data, StudyDefinition, "")
    for key in ("benchmark", "method"):
        if key not in data:
            raise InputError(f"missing field {key!r}")
    benchmark = schema.check_choice("benchmark", data["benchmark"], benchmark_names())
    method = schema.check_choice("method", data["method"], METHODS)
    values: dict[str, Any] = {"benchmark": benchmark, "method": method}
    if method == "pi":
        values.update(_parse_pi(data, benchmark))
    else:
        values.update(_parse_agent(data, method))
    values["trials"] = _count("trials", data.get("trials", StudyDefinition.trials), 1)
    values["workers"] = _count("workers", data.get("workers", StudyDefinition.workers), 1)
    values["seed"] = _count("seed", data.get("seed", StudyDefinition.seed), 0)
    values["sampler"] = _parse_sampler(data.get("sampler") or {})
    values["pruner"] = _parse_pruner(data.get("pruner") or {}, method)
    values["objective"] = _parse_objective(data.get("objective") or {}, benchmark, method)
    values["lease"] = _parse_lease(data.get("lease") or {})
    return StudyDefinition(**values)


def _parse_agent(data: dict[str, Any], method: str) -> dict[str, Any]:
    algo = schema.check_choice("algo", data.get("algo", "ddpg"), schema.ALGOS)
    if "budget_steps" not in data:
        raise InputError("missing field 'budget_steps' (training steps per trial)")
    budget = _count("budget_steps", data["budget_steps"], 1)
    evaluations = _count("evaluations", data.get("evaluations", 1), 1)
    if evaluations > budget:
        raise InputError(f"evaluations = {evaluations} must be in [1, budget_steps = {budget}]")
    search = data.get("search", "all")
    if search != "all":
        if not isinstance(search, list) or not all(isinstance(name, str) for name in search):
            raise InputError("search: expected 'all' or a list of hyperparameter names")
        for name in search:
            schema.field_for(name, method, algo)
    fixed = _mapping("fixed", data.get("fixed") or {})
    for name in fixed:
        schema.field_for(name, method, algo)
    if search != "all":
        both = [name for name in search if name in fixed]
        if both:
            raise InputError(f"search: {both[0]} is both searched and fixed")
    # the fixed values must make a valid config with the table's defaults for the rest
    schema.validate(fixed, method, algo)
    names = schema.search_fields(method, algo) if search == "all" else search
    if not [name for name in names if name not in fixed]:
        raise InputError("search: empty search space (every searched field is fixed)")
    return {"algo": algo, "budget_steps": budget, "evaluations": evaluations, "search": search, "fixed": fixed}


def _parse_pi(data: dict[str, Any], benchmark: str) -> dict[str, Any]:
    from envs.grid.pi import GridPIGains

    if benchmark != "grid":
        raise InputError("method pi: only the grid's cascade PI is tuned by a study (the drive's PI "
                         "follows the symmetrical optimum)")
    for key in AGENT_ONLY_KEYS:
        if key in data:
            raise InputError(f"{key}: not used by method pi (no training)")
    search = data.get("search")
    if not isinstance(search, dict) or not search:
        raise InputError("search: empty search space; method pi needs {gain: {low, high, log}} for "
                         f"one or more of {', '.join(PI_GAINS)}")
    ranges = {}
    for name, spec in search.items():
        if name not in PI_GAINS:
            raise InputError(f"search: unknown gain {name!r}; searchable: {', '.join(PI_GAINS)}")
        spec = _mapping(f"search.{name}", spec)
        _check_keys(spec, GainRange, f"search.{name}.")
        for key in ("low", "high"):
            if key not in spec:
                raise InputError(f"search.{name}: missing field {key!r}")
        low = schema.parse_number(f"search.{name}.low", spec["low"])
        high = schema.parse_number(f"search.{name}.high", spec["high"])
        log_scale = _flag(f"search.{name}.log", spec.get("log", False))
        if not low < high or (log_scale and low <= 0):
            raise InputError(f"search.{name}: need low < high{' and low > 0 (log scale)' if log_scale else ''}, "
                             f"got [{low:g}, {high:g}]")
        ranges[name] = GainRange(low, high, log_scale)
    fixed = _mapping("fixed", data.get("fixed") or {})
    gain_fields = [f.name for f in dataclasses.fields(GridPIGains)]
    for name, value in fixed.items():
        if name not in gain_fields:
            raise InputError(f"fixed: unknown PI setting {name!r}; known: {', '.join(gain_fields)}")
        if name in ranges:
            raise InputError(f"search: {name} is both searched and fixed")
        fixed[name] = schema.parse_number(f"fixed.{name}", value)
    return {"search": ranges, "fixed": fixed}


def _parse_sampler(data: Any) -> SamplerSpec:
    data = _mapping("sampler", data)
    _check_keys(data, SamplerSpec, "sampler.")
    name = schema.check_choice("sampler.name", data.get("name", SamplerSpec.name), SAMPLERS)
    if name == "cmaes":
        try:
            import cmaes  # noqa: F401  (optuna's CmaEsSampler needs it)
        except ImportError:
            raise InputError("sampler.name = cmaes needs the 'cmaes' package (pip install cmaes)") from None
    return SamplerSpec(name, _count("sampler.startup_trials", data.get("startup_trials", SamplerSpec.startup_trials), 0))


def _parse_pruner(data: Any, method: str) -> PrunerSpec:
    data = _mapping("pruner", data)
    _check_keys(data, PrunerSpec, "pruner.")
    name = schema.check_choice("pruner.name", data.get("name", PrunerSpec.name), tuple(PRUNER_OPTIONS))
    for key in data:
        if key != "name" and key not in PRUNER_OPTIONS[name]:
            raise InputError(f"pruner.{key}: not an option of pruner {name}"
                             + (f" (options: {', '.join(PRUNER_OPTIONS[name])})" if PRUNER_OPTIONS[name] else ""))
    if name != "none" and method == "pi":
        raise InputError(f"pruner.name = {name}: method pi reports no intermediate values; use none")
    minimum = {"startup_trials": 0, "warmup_evaluations": 0, "min_evaluations": 1, "reduction_factor": 2}
    options = {key: _count(f"pruner.{key}", data[key], minimum[key]) for key in PRUNER_OPTIONS[name] if key in data}
    return PrunerSpec(name, **options)


def _parse_objective(data: Any, benchmark: str, method: str) -> ObjectiveSpec:
    from envs.registry import get_test_case

    data = _mapping("objective", data)
    _check_keys(data, ObjectiveSpec, "objective.")
    spec = ObjectiveSpec(
        test_case=str(data.get("test_case", ObjectiveSpec.test_case)),
        options=_mapping("objective.options", data.get("options") or {}),
        seeds_per_trial=_count("objective.seeds_per_trial", data.get("seeds_per_trial", 1), 1),
        aggregate=schema.check_choice("objective.aggregate", data.get("aggregate", "mean"), ("mean", "median")),
        on_diverged=schema.check_choice("objective.on_diverged", data.get("on_diverged", "prune"), ("prune", "fail")))
    if method == "pi" and spec.seeds_per_trial != 1:
        raise InputError("objective.seeds_per_trial: method pi is deterministic; leave it at 1")
    try:
        get_test_case(benchmark, spec.test_case, **spec.options)
    except TypeError as exc:
        raise InputError(f"objective.options: {exc}") from None
    return spec


def _parse_lease(data: Any) -> lease.LeasePolicy:
    data = _mapping("lease", data)
    _check_keys(data, lease.LeasePolicy, "lease.")
    defaults = lease.LeasePolicy()
    policy = lease.LeasePolicy(
        heartbeat_s=_count("lease.heartbeat_s", data.get("heartbeat_s", defaults.heartbeat_s), 1),
        grace_s=_count("lease.grace_s", data.get("grace_s", defaults.grace_s), 1),
        max_retries=_count("lease.max_retries", data.get("max_retries", defaults.max_retries), 0))
    if policy.grace_s <= policy.heartbeat_s:
        raise InputError(f"lease.grace_s = {policy.grace_s} must exceed lease.heartbeat_s = {policy.heartbeat_s}")
    return policy


def _check_keys(data: dict[str, Any], spec: type, prefix: str) -> None:
    allowed = [f.name for f in dataclasses.fields(spec)]
    for key in data:
        if key not in allowed:
            raise InputError(f"unknown field {prefix}{key!s}; allowed: {', '.join(allowed)}")


def _mapping(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InputError(f"{name}: expected a mapping, got {type(value).__name__}")
    return dict(value)


def _count(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InputError(f"{name} = {value!r} must be an integer >= {minimum}")
    return int(value)


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"{name} = {value!r} must be true or false")
    return value


# --- fingerprint and provenance -------------------------------------------------------------------

def search_signature(definition: StudyDefinition) -> dict[str, str]:
    """Each searched parameter with its range as text: what the search space is."""
    if not definition.is_agent:
        return {name: f"[{r.low:g}, {r.high:g}]{' log' if r.log else ''}" for name, r in definition.search.items()}
    return {name: f"{schema.FIELDS[name].kind} {schema.FIELDS[name].range_text()}" for name in definition.searched}


def fingerprint_parts(definition: StudyDefinition) -> dict[str, Any]:
    """What a trial's value depends on; sampler, pruner, budget, workers and lease may change."""
    d = definition
    return {"problem": {"benchmark": d.benchmark, "method": d.method, "algo": d.algo,
                        "budget_steps": d.budget_steps, "evaluations": d.evaluations},
            "search space": search_signature(d),
            "fixed values": d.fixed,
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
    from hpo.training import git_revision, package_versions
    return {"versions": package_versions(), "git_revision": git_revision()}


# --- samplers, pruners, objectives ---------------------------------------------------------------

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
    spec = definition.pruner
    if spec.name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=spec.startup_trials,
                                           n_warmup_steps=spec.warmup_evaluations * definition.eval_every)
    if spec.name == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=spec.min_evaluations * definition.eval_every,
                                                      reduction_factor=spec.reduction_factor)
    return optuna.pruners.NopPruner()


def diverged(trial: optuna.Trial, reason: str, on_diverged: str) -> float:
    """Record why a run diverged; prune it, or return NaN (optuna fails the trial)."""
    trial.set_user_attr("diverged", reason)
    if on_diverged == "prune":
        raise optuna.TrialPruned(f"diverged: {reason}")
    return math.nan


class PIObjective:
    """The grid cascade PI with the trial's gains on the objective test case: no training."""

    def __init__(self, definition: StudyDefinition):
        from envs.registry import get_test_case
        self.definition = definition
        self.test_case = get_test_case(definition.benchmark, definition.objective.test_case,
                                       **definition.objective.options)

    def __call__(self, trial: optuna.Trial) -> float:
        from envs.grid.pi import GridCascadePI, GridPIGains

        gains = {name: trial.suggest_float(name, r.low, r.high, log=r.log)
                 for name, r in self.definition.search.items()}
        controller = GridCascadePI(GridPIGains(**self.definition.fixed, **gains))
        try:
            result = self.test_case.run(controller)
        except FloatingPointError as exc:
            return diverged(trial, str(exc), self.definition.objective.on_diverged)
        trial.set_user_attr("mean_reward_noise_free", result.mean_reward_noise_free)
        return result.mean_reward


class AgentObjective:
    """Train `seeds_per_trial` agents with the trial's config and score them on the test case.

    Seed k's evaluation at training step s is reported at step k * budget_steps + s, so every
    trial's intermediate values line up for the pruner.
    """

    def __init__(self, definition: StudyDefinition):
        from envs.registry import get_test_case
        self.definition = definition
        self.test_case = get_test_case(definition.benchmark, definition.objective.test_case,
                                       **definition.objective.options)

    def __call__(self, trial: optuna.Trial) -> float:
        from hpo import training

        d = definition = self.definition
        config = schema.suggest(trial, d.method, searched=d.searched, fixed=d.fixed, algo=d.algo)
        seeds = trial_seeds(trial.user_attrs["seed"], definition.objective.seeds_per_trial)
        trial.set_user_attr("seeds", seeds)
        values, noise_free = [], []
        for k, seed in enumerate(seeds):
            report = functools.partial(self._report, trial, config, offset=k * d.budget_steps)
            try:
                result = training.train(config, benchmark=d.benchmark, method=d.method, algo=d.algo, seed=seed,
                                        steps=d.budget_steps, out_dir=None, progress=False,
                                        eval_callback=report, eval_every=d.eval_every)
                score = self._score(result.model, config)
            except FloatingPointError as exc:
                return diverged(trial, f"seed {seed}: {exc}", d.objective.on_diverged)
            trial.report(score.mean_reward, k * d.budget_steps + d.budget_steps)
            values.append(score.mean_reward)
            noise_free.append(score.mean_reward_noise_free)
        trial.set_user_attr("seed_values", values)
        trial.set_user_attr("mean_reward_noise_free", aggregate(noise_free, d.objective.aggregate))
        return aggregate(values, d.objective.aggregate)

    def _score(self, model, config: dict[str, Any]):
        from hpo.evaluation import evaluate_model

        d = self.definition
        result = evaluate_model(model, {"benchmark": d.benchmark, "method": d.method, "config": config}, self.test_case)
        if not math.isfinite(result.mean_reward):
            raise FloatingPointError(f"non-finite mean reward {result.mean_reward}")
        return result

    def _report(self, trial: optuna.Trial, config: dict[str, Any], model, step: int, *, offset: int) -> None:
        value = self._score(model, config).mean_reward
        trial.report(value, offset + step)
        if trial.should_prune():
            raise optuna.TrialPruned(f"value {value:.5g} at step {step}")


def trial_seeds(seed: int, count: int) -> list[int]:
    """The training seeds of a trial: its seed, then independent ones derived from it."""
    if count == 1:
        return [int(seed)]
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(count) % 2 ** 31]


def aggregate(values: list[float], how: str) -> float:
    return float(statistics.median(values) if how == "median" else statistics.fmean(values))


def make_objective(definition: StudyDefinition) -> Callable[[optuna.Trial], float]:
    return AgentObjective(definition) if definition.is_agent else PIObjective(definition)


def paper_params(definition: StudyDefinition) -> dict[str, Any]:
    """The paper's best configuration (the authors' PI gains) as the study's trial params."""
    if not definition.is_agent:
        from envs.grid.pi import GridPIGains
        params = {name: getattr(GridPIGains(), name) for name in definition.searched}
        for name, value in params.items():
            r = definition.search[name]
            if not r.low <= value <= r.high:
                raise InputError(f"--enqueue-paper: the authors' {name} = {value:g} is outside the searched "
                                 f"range [{r.low:g}, {r.high:g}]")
        return params
    config = schema.paper_config(definition.benchmark, definition.method, definition.algo)
    derived = {d.field: d for d in schema.DERIVED.values()}
    params = {}
    for name in definition.searched:
        if name in derived:
            d = derived[name]
            params[d.name] = _invert(d, config[d.field], config[d.base])
        else:
            params[name] = config[name]
    return params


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


# --- running a study -------------------------------------------------------------------------------

def _open(url: str, name: str, *, sampler_seed: int | None = None) -> tuple[optuna.Study, StudyDefinition]:
    """The study, on a storage with its lease's heartbeat, and its stored definition."""
    study = storage.load_study(storage.open_storage(url), name)
    if "definition" not in study.user_attrs:
        raise InputError(f"study {name!r} was not made by `sec-hpo study launch` (no stored definition)")
    definition = parse_definition(study.user_attrs["definition"])
    sampler = make_sampler(definition.sampler, sampler_seed) if sampler_seed is not None else None
    pruner = make_pruner(definition) if definition.is_agent else None
    opened = storage.open_storage(url, **definition.lease.storage_options())
    return storage.load_study(opened, name, sampler=sampler, pruner=pruner), definition


def _store_definition(study: optuna.Study, definition: StudyDefinition, source: str | None) -> None:
    study.set_user_attr("definition", definition.to_dict())
    study.set_user_attr("fingerprint", fingerprint(definition))
    study.set_user_attr("fingerprint_parts", fingerprint_parts(definition))
    study.set_user_attr("source", source)
    study.set_user_attr("provenance", provenance())


def _study_worker(url: str, name: str, worker: worker_pool.Worker) -> None:
    """What each worker process runs: this study's trials with its own sampler seed."""
    import warnings
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    study, definition = _open(url, name, sampler_seed=worker.seed)
    worker_pool.run_trials(worker, study, make_objective(definition), budget=definition.trials,
                           policy=definition.lease, base_seed=definition.seed)


def _run(url: str, name: str) -> None:
    """Run the stored definition of study `name` to its budget in its worker processes.

    A pool ends short of the budget when a worker was killed after the others had stopped
    taking trials; its re-queued trial then gets a new pool, as long as pools make progress.
    """
    study, definition = _open(url, name)
    launch_number = int(study.user_attrs.get("launches", 0)) + 1
    study.set_user_attr("launches", launch_number)
    study.set_user_attr(worker_pool.HALTED_ATTR, None)
    lease.reap_stale(study, definition.lease)
    progress = -1
    for pool_number in itertools.count():
        finished = _finished(study)
        if finished == progress or not worker_pool.wants_work(study, definition.trials):
            return      # done, or the last pool finished nothing: what is left waits for `resume`
        progress = finished
        # new sampler seeds per pool: a resumed random sampler must not replay its draws
        seeds = [int(s) for s in np.random.SeedSequence([definition.seed, launch_number, pool_number])
                 .generate_state(definition.workers) % 2 ** 31]
        try:
            worker_pool.run_pool(functools.partial(_study_worker, url, name), seeds)
        finally:
            # every local worker has exited: their unfinished trials are stale now, not RUNNING
            lease.reap_stale(study, definition.lease)


def _finished(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=worker_pool.FINISHED))


def launch(path: str | Path, *, name: str | None = None, storage_url: str | None = None,
           trials: int | None = None, workers: int | None = None, enqueue_paper: bool = False) -> StudyStatus:
    """Create the study of definition file `path` (name: the file's stem) and run it to its budget."""
    definition = load_definition(path).with_overrides(trials, workers)
    name = name if name is not None else Path(path).stem
    if not name.strip():
        raise InputError("--name must not be empty")
    params = paper_params(definition) if enqueue_paper else None
    url = storage.resolve_url(storage_url)
    storage.check_writable(url)
    study = storage.create_study(storage.open_storage(url, create=True), name)
    _store_definition(study, definition, str(Path(path).resolve()))
    if params is not None:
        study.enqueue_trial(params, user_attrs={"source": "paper"})
    _run(url, name)
    return status(name, storage_url=url)


def resume(name: str, *, storage_url: str | None = None, trials: int | None = None, workers: int | None = None,
           definition_path: str | Path | None = None, force: bool = False) -> StudyStatus:
    """Continue a study: reap its stale trials, then run to its budget (`trials` raises it).

    The definition is re-read from `definition_path`, else from the file the study was launched
    from if it still exists, else the stored copy is used. A definition whose fingerprint differs
    from the study's is refused unless `force` (then it is adopted).
    """
    url = storage.resolve_url(storage_url)
    study, stored = _open(url, name)
    source = str(Path(definition_path).resolve()) if definition_path is not None else study.user_attrs.get("source")
    read_file = definition_path is not None or (source is not None and Path(source).is_file())
    definition = (load_definition(source) if read_file else stored).with_overrides(trials, workers)
    if fingerprint(definition) != study.user_attrs.get("fingerprint"):
        changes = describe_changes(study.user_attrs.get("fingerprint_parts", {}), fingerprint_parts(definition))
        if not force:
            raise InputError(f"study {name!r}: {source if read_file else 'its definition'} changed since launch: "
                             f"{changes or 'schema'}; "
                             f"restore it, launch a new study with --name, or pass --force to adopt it")
        log.warning("study %s adopts the changed definition (%s)", name, changes)
    _warn_provenance(name, study.user_attrs.get("provenance", {}))
    _store_definition(study, definition, source)
    _run(url, name)
    return status(name, storage_url=url)


def _warn_provenance(name: str, launched: dict[str, Any]) -> None:
    now = provenance()
    changed = [key for key, value in now["versions"].items() if launched.get("versions", {}).get(key) != value]
    if changed:
        log.warning("study %s: package versions changed since launch: %s", name, ", ".join(changed))
    if launched.get("git_revision") not in (None, now["git_revision"]):
        log.warning("study %s: code revision %s differs from launch (%s)", name, now["git_revision"][:12],
                    str(launched["git_revision"])[:12])


# --- reading a study --------------------------------------------------------------------------------

@dataclass
class RunningTrial:
    number: int
    worker: int | None
    pid: int | None
    host: str | None
    age_s: float
    stale: str | None          # why it is stale, None while its holder lives


@dataclass
class StudyStatus:
    name: str
    storage_url: str
    budget: int
    counts: dict[str, int]
    best_number: int | None
    best_value: float | None
    best_params: dict[str, Any]
    running: list[RunningTrial]
    halted: str | None

    @property
    def finished(self) -> int:
        return self.counts.get("COMPLETE", 0) + self.counts.get("PRUNED", 0)

    def text(self) -> str:
        counts = ", ".join(f"{state} {n}" for state, n in self.counts.items() if n)
        lines = [f"study {self.name}: {self.finished}/{self.budget} finished ({counts or 'no trials'})"]
        if self.halted:
            lines.append(f"  halted on a code error: {self.halted}")
        if self.best_number is not None:
            params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.best_params.items())
            lines.append(f"  best: trial {self.best_number}, value {self.best_value:.6g} ({params})")
        for r in self.running:
            state = f"STALE: {r.stale}" if r.stale else "alive"
            lines.append(f"  running: trial {r.number} on worker {r.worker} (pid {r.pid}, {r.host}), "
                         f"{r.age_s:.0f} s, {state}")
        return "\n".join(lines)


def status(name: str, *, storage_url: str | None = None) -> StudyStatus:
    url = storage.resolve_url(storage_url)
    study, definition = _open(url, name)
    trials = study.get_trials(deepcopy=False)
    counts = {state.name: n for state, n in worker_pool.trial_counts(study).items()}
    stale = {trial.number: reason for trial, reason in lease.stale_trials(study, definition.lease)}
    now = datetime.datetime.now()
    running = [RunningTrial(t.number, t.user_attrs.get("worker"), t.user_attrs.get("pid"), t.user_attrs.get("host"),
                            (now - t.datetime_start).total_seconds() if t.datetime_start else 0.0,
                            stale.get(t.number))
               for t in trials if t.state == TrialState.RUNNING]
    best = _best_trial(study)
    return StudyStatus(name, url, definition.trials, counts, best.number if best else None,
                       best.value if best else None, dict(best.params) if best else {}, running,
                       study.user_attrs.get(worker_pool.HALTED_ATTR))


def _best_trial(study: optuna.Study) -> FrozenTrial | None:
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return max(complete, key=lambda t: t.value) if complete else None


def trials_frame(name: str, *, storage_url: str | None = None):
    """One row per trial: state, value, seed, holder, durations, retry origin, reasons, params
    (params_*), every other user attr (attr_*) and the intermediate values (step_<training step>)."""
    import pandas as pd

    study, _ = _open(storage.resolve_url(storage_url), name)
    rows = []
    for t in study.get_trials(deepcopy=False):
        duration = (t.datetime_complete - t.datetime_start).total_seconds() \
            if t.datetime_complete and t.datetime_start else None
        row: dict[str, Any] = {"number": t.number, "state": t.state.name, "value": t.value,
                               "retry_of": lease.retried_from(t), "datetime_start": t.datetime_start,
                               "datetime_complete": t.datetime_complete, "duration_s": duration}
        row.update({f"params_{k}": v for k, v in t.params.items()})
        row.update({f"attr_{k}": json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in t.user_attrs.items()})
        row.update({f"step_{step}": value for step, value in sorted(t.intermediate_values.items())})
        rows.append(row)
    frame = pd.DataFrame(rows)
    if len(frame):
        frame["retry_of"] = frame["retry_of"].astype("Int64")
    return frame


def export(name: str, *, fmt: str, out: str | Path | None = None, storage_url: str | None = None) -> Path:
    """Write the trials table (`trials_frame`) as csv or parquet; returns the file."""
    schema.check_choice("--format", fmt, ("csv", "parquet"))
    out = Path(out) if out is not None else Path(f"{name}_trials.{fmt}")
    if not out.parent.is_dir():
        raise InputError(f"--out: directory {out.parent} does not exist")
    frame = trials_frame(name, storage_url=storage_url)
    if fmt == "csv":
        frame.to_csv(out, index=False)
    else:
        frame.to_parquet(out, index=False)
    return out


def best(name: str, *, out: str | Path, storage_url: str | None = None) -> Path:
    """Write the best trial's configuration: a run file (hpo.schema) for agents, which `sec-hpo
    train --config` and sweeps read; for pi the gains under `config`."""
    out = Path(out)
    if not out.parent.is_dir():
        raise InputError(f"--out: directory {out.parent} does not exist")
    study, definition = _open(storage.resolve_url(storage_url), name)
    trial = _best_trial(study)
    if trial is None:
        raise InputError(f"study {name!r} has no complete trial yet")
    if definition.is_agent:
        config = schema.config_from_params(trial.params, definition.method, definition.fixed, definition.algo)
        data = {"benchmark": definition.benchmark, "method": definition.method, "algo": definition.algo,
                "steps": definition.budget_steps, "config": config}
    else:
        data = {"benchmark": definition.benchmark, "method": "pi", "config": {**definition.fixed, **trial.params}}
    header = f"# best trial {trial.number} of study {name}: value {trial.value:.6g}, seed {trial.user_attrs.get('seed')}\n"
    out.write_text(header + yaml.safe_dump(data, sort_keys=False))
    return out
