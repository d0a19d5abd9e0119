"""Seed sweeps: seeds x methods (x configurations) trained from one configuration, every agent
scored on every test case of its benchmark, everything stored — `sec-hpo sweep`.

A sweep is an Optuna study (same storage, leases, workers and fingerprint as the HPO studies) whose
problem is hpo.studies.sweep_problem.SweepProblem and whose trials are the enqueued cells. The
configuration comes from `paper` (the paper's, per method), a run file (its configuration for its
method; another method keeps the fields it has, SEC-only ones at the paper's values), or
`study:NAME[#K]` (the K best trials of an agent study, re-trained on the sweep's seeds, which must
not be seeds the study tuned on unless `allow_tuning_seeds`).

Running a sweep again with the same name and configuration adds the cells of new seeds and runs
what is not done; a different configuration under an existing name is refused.
"""
from __future__ import annotations

import dataclasses
import datetime
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from envs.errors import InputError
from hpo import lease, schema, storage
from hpo.studies.definition import MAX_SEED, StudyDefinition, describe_changes, fingerprint, fingerprint_parts
from hpo.executors import get_executor
from hpo.studies.engine import SEED_POOL_ATTR, open_study, run as run_study, serve as serve_study, store_definition
from hpo.studies.results import ranked_trials
from hpo.studies.sweep_problem import SweepConfig, SweepProblem, check_engine

DEFAULT_ROOT = Path("runs") / "sweeps"
MAX_CELLS = 1_000_000


def parse_seeds(text: str) -> list[int]:
    """'100-131', '0,1,5-7' -> the seeds, in order, without repeats; InputError for anything else."""
    seeds: list[int] = []
    for part in str(text).replace(" ", ",").split(","):
        if not part:
            continue
        low, sep, high = part.partition("-")
        try:
            first, last = int(low), int(high) if sep else int(low)
        except ValueError:
            raise InputError(f"--seeds {text!r}: expected seeds like 100-131 or 0,1,5-7") from None
        if first > last:
            raise InputError(f"--seeds {part}: the range is empty (from {first} down to {last}); write {last}-{first}")
        if first < 0 or last > MAX_SEED:
            raise InputError(f"--seeds {part}: seeds must be in [0, {MAX_SEED}]")
        if last - first >= MAX_CELLS:
            raise InputError(f"--seeds {part}: at most {MAX_CELLS} seeds")
        seeds.extend(s for s in range(first, last + 1) if s not in seeds)
    if not seeds:
        raise InputError(f"--seeds {text!r}: no seeds")
    return seeds


@dataclass(frozen=True)
class ConfigSource:
    """What `--config` resolved to."""

    configs: tuple[SweepConfig, ...]
    benchmark: str | None = None       # the source's own benchmark and budget, where it has them
    steps: int | None = None
    algo: str = "ddpg"
    methods: tuple[str, ...] = ()      # the source's own method(s)
    tuning_seeds: tuple[int, ...] = ()


def _for_method(config: dict[str, Any], method: str, algo: str) -> dict[str, Any]:
    """`config` as a config of `method`: the fields that exist for it (the rest keep the schema's values)."""
    names = {f.name for f in schema.fields_for(method, algo)}
    return schema.validate({k: v for k, v in config.items() if k in names}, method, algo)


def resolve_config(source: str, benchmark: str | None, methods: list[str], storage_url: str | None) -> ConfigSource:
    if source == "paper":
        return ConfigSource((SweepConfig("paper", {m: schema.paper_config(benchmark or "grid", m) for m in methods}),))
    if source.startswith("study:"):
        return _from_study(source[len("study:"):], methods, storage_url)
    spec = schema.read_run_file(source)
    configs = {m: _for_method(spec.config, m, spec.algo) for m in methods or [spec.method]}
    return ConfigSource((SweepConfig(Path(source).stem, configs),), spec.benchmark, spec.steps, spec.algo, (spec.method,))


def _from_study(text: str, methods: list[str], storage_url: str | None) -> ConfigSource:
    from hpo.studies.agent_problem import AgentProblem

    name, _, top = text.partition("#")
    k = int(top) if top.isdigit() and int(top) >= 1 else None
    if top and k is None:
        raise InputError(f"--config study:{text}: expected study:NAME or study:NAME#K with K >= 1")
    url = storage.resolve_url(storage_url)
    if not storage.study_exists(url, name):
        raise InputError(f"--config study:{name}: no study named {name!r} in {storage.display_url(url)}")
    study, definition = open_study(url, name, read_only=True)
    problem = definition.problem
    if not isinstance(problem, AgentProblem):
        raise InputError(f"--config study:{name}: a {definition.method} study has no agent configuration to sweep")
    complete = ranked_trials(study, definition)
    if not complete:
        raise InputError(f"--config study:{name}: the study has no complete trial yet")
    chosen = complete[:k or 1]
    configs = tuple(SweepConfig(f"trial{t.number}", {m: _for_method(problem.trial_config(t), m, problem.algo)
                                                     for m in methods or [problem.method]},
                                t.values[0], t.number) for t in chosen)
    # the seeds the trials used and the whole pool they drew from (a resumed study draws more)
    used = {int(s) for t in study.get_trials(deepcopy=False)
            for s in t.user_attrs.get("seeds", [t.user_attrs["seed"]] if "seed" in t.user_attrs else [])}
    pool = study.user_attrs.get(SEED_POOL_ATTR)
    tuning = sorted(used | (set(range(pool["low"], pool["high"] + 1)) if pool else set()))
    return ConfigSource(configs, definition.benchmark, problem.budget_steps, problem.algo, (problem.method,), tuple(tuning))


def run(*, config: str = "paper", benchmark: str | None = None, methods: list[str] | None = None,
        seeds: str | list[int], steps: int | None = None, workers: int = 1, name: str,
        test_cases: list[str] | None = None, storage_url: str | None = None, root: str | Path | None = None,
        allow_tuning_seeds: bool = False, executor: str = "local", scheduler: str | None = None,
        progress: bool = True, create_only: bool = False, engine: str | None = None,
        batch_size: int | None = None) -> SweepStatus:
    """Create sweep `name` (or add new seeds to it) and train its cells that are not done
    (`create_only`: only create and enqueue; `resume` or workers train them later). `engine` and
    `batch_size` (None: the sweep's, for a new one sb3 and 8) become the sweep's settings."""
    from envs.registry import get_benchmark

    name = storage.check_study_name(name)
    methods = list(dict.fromkeys(methods or []))
    for method in methods:
        schema.check_choice("--methods", method, schema.METHODS)
    seed_list = parse_seeds(seeds) if isinstance(seeds, str) else [int(s) for s in seeds]
    url = storage.resolve_url(storage_url)
    source = resolve_config(config, benchmark, methods, url)
    methods = methods or list(source.methods) or list(schema.METHODS)
    benchmark = benchmark or source.benchmark or "grid"
    bench = get_benchmark(benchmark)
    if source.benchmark not in (None, benchmark):
        raise InputError(f"--benchmark {benchmark}: --config {config} is a {source.benchmark} configuration")
    steps = steps if steps is not None else source.steps
    if steps is None:
        raise InputError("--steps: the paper's configuration has no budget of its own here; give --steps N")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InputError(f"--steps {steps!r} must be an integer >= 1")
    cases = list(dict.fromkeys(test_cases or bench.test_case_names()))
    for case in cases:
        if case not in bench.test_case_names():
            raise InputError(f"--testcases: unknown {benchmark} test case {case!r}; choose from "
                             f"{', '.join(bench.test_case_names())}")
    tuned = sorted(set(seed_list) & set(source.tuning_seeds))
    if tuned and not allow_tuning_seeds:
        raise InputError(f"--seeds: seed {tuned[0]} was a tuning seed of {config}"
                         f"{f' (and {len(tuned) - 1} more)' if len(tuned) > 1 else ''}; test on fresh seeds, or pass "
                         "--allow-tuning-seeds")
    if workers < 1 or workers > 4096:
        raise InputError(f"--workers {workers} must be in [1, 4096]")
    root = Path(root) if root is not None else DEFAULT_ROOT / name
    storage.check_writable(url)
    get_executor(executor, scheduler)

    existing = storage.study_exists(url, name)
    stored_seeds: list[int] = []
    if existing:
        study, stored = open_study(url, name)
        if stored.method != "sweep":
            raise InputError(f"{name!r} is a {stored.method} study, not a sweep; pick another --name")
        stored_seeds = list(stored.problem.seeds)
        root = Path(stored.problem.root)
        engine = engine if engine is not None else stored.problem.engine
        batch_size = batch_size if batch_size is not None else stored.problem.batch_size
    settings = check_engine(engine, batch_size, benchmark, source.algo)
    _check_executor(settings["engine"], executor)
    problem = SweepProblem(algo=source.algo, steps=steps, methods=tuple(methods),
                           seeds=tuple(dict.fromkeys([*stored_seeds, *seed_list])), configs=source.configs,
                           test_cases=tuple(cases), root=str(root.resolve()), source=config,
                           tuning_seeds=source.tuning_seeds, **settings)
    cells = len(problem.configs) * len(problem.methods) * len(problem.seeds)
    if cells > MAX_CELLS:
        raise InputError(f"{cells} cells: at most {MAX_CELLS} per sweep")
    definition = StudyDefinition(benchmark, "sweep", problem, trials=cells, workers=workers)
    if existing:
        if fingerprint(definition) != study.user_attrs.get("fingerprint"):
            changes = describe_changes(study.user_attrs.get("fingerprint_parts", {}), fingerprint_parts(definition))
            overlap = sorted(set(seed_list) & set(stored_seeds))
            raise InputError(f"sweep {name!r} exists with a different configuration ({changes})"
                             + (f"; seeds {_seed_text(overlap)} would be trained twice" if overlap else "")
                             + "; pick another --name")
    else:
        study = storage.create_study(storage.open_storage(url, create=True), name)
    store_definition(study, definition, config, {"workers": workers})
    enqueue_cells(study, definition)
    if create_only:
        return status(name, storage_url=url)
    return _run(url, name, executor=executor, scheduler=scheduler, progress=progress)


def _check_executor(engine: str, executor: str) -> None:
    if engine == "batched" and executor != "local":
        raise InputError(f"--executor {executor}: engine batched trains a batch of cells in one worker process; "
                         "use --executor local or --engine sb3")


def _seed_text(seeds: list[int]) -> str:
    return ", ".join(map(str, seeds[:5])) + (f" and {len(seeds) - 5} more" if len(seeds) > 5 else "")


def enqueue_cells(study: optuna.Study, definition: StudyDefinition) -> int:
    """Enqueue every cell of the definition that the sweep does not hold yet; returns how many."""
    known = {t.user_attrs["cell"]["key"] for t in study.get_trials(deepcopy=False) if "cell" in t.user_attrs}
    added = 0
    for cell in definition.problem.cells(definition.benchmark):
        if cell["key"] not in known:
            study.enqueue_trial({}, user_attrs={"cell": cell, "seed": cell["seed"]})
            added += 1
    return added


def resume(name: str, *, storage_url: str | None = None, workers: int | None = None, executor: str = "local",
           scheduler: str | None = None, progress: bool = True, engine: str | None = None,
           batch_size: int | None = None) -> SweepStatus:
    """Continue a sweep: killed cells (stale) and failed ones (up to the retry cap) run again;
    `workers`, `engine` and `batch_size` (None: as before) become the sweep's."""
    get_executor(executor, scheduler)
    url = storage.resolve_url(storage_url)
    study, definition = _open_sweep(url, name)
    problem = definition.problem
    settings = check_engine(engine if engine is not None else problem.engine,
                            batch_size if batch_size is not None else problem.batch_size, definition.benchmark,
                            problem.algo)
    _check_executor(settings["engine"], executor)
    if workers is not None and (workers < 1 or workers > 4096):
        raise InputError(f"--workers {workers} must be in [1, 4096]")
    changed = dataclasses.replace(definition, workers=workers if workers is not None else definition.workers,
                                  problem=dataclasses.replace(problem, **settings))
    if changed != definition:
        store_definition(study, changed, study.user_attrs.get("source"), {"workers": changed.workers})
    latest = _latest_attempts(study)
    for trial in latest.values():
        if trial.state == TrialState.FAIL:
            lease.requeue(study, trial, policy=definition.lease, reason=f"sweep resume after: {trial.user_attrs.get('error', trial.user_attrs.get('fail_reason', 'failure'))}"[:300])
    return _run(url, name, executor=executor, scheduler=scheduler, progress=progress)


def serve(name: str, *, storage_url: str | None = None, index: int = 0) -> SweepStatus:
    """Train cells of sweep `name` in this process until none are queued (`sweep worker`)."""
    url = storage.resolve_url(storage_url)
    study, definition = _open_sweep(url, name)
    _store_baseline(study, definition)
    serve_study(url, name, index=index)
    return status(name, storage_url=url)


def _open_sweep(url: str, name: str) -> tuple[optuna.Study, StudyDefinition]:
    study, definition = open_study(url, name)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep (see `sec-hpo study status {name}`)")
    return study, definition


def _run(url: str, name: str, *, executor: str, scheduler: str | None, progress: bool) -> SweepStatus:
    study, definition = _open_sweep(url, name)
    _store_baseline(study, definition)
    bar = _Progress(study, len(definition.problem.cells(definition.benchmark)), name) if progress else None
    try:
        run_study(url, name, executor=executor, scheduler=scheduler, on_tick=bar.update if bar else None)
    finally:
        if bar:
            bar.close()
    return status(name, storage_url=url)


def _store_baseline(study: optuna.Study, definition: StudyDefinition) -> None:
    """The benchmark's baseline (PI) on every test case of the sweep, once per sweep."""
    from envs.registry import get_benchmark

    baseline = dict(study.user_attrs.get("baseline", {}))
    missing = [case for case in definition.problem.test_cases if case not in baseline]
    if not missing:
        return
    bench = get_benchmark(definition.benchmark)
    for case in missing:
        baseline[case] = bench.test_case(case).run(bench.baseline()).summary()
    study.set_user_attr("baseline", baseline)


class _Progress:
    """A bar over the sweep's cells with an ETA on a terminal; elsewhere a line per finished cell."""

    def __init__(self, study: optuna.Study, total: int, name: str):
        self.study, self.total = study, total
        self.done = self._done()
        self.tty = sys.stderr.isatty()
        if self.tty:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=self.done, desc=f"sweep {name}", unit="cell", file=sys.stderr)
        else:
            print(f"sweep {name}: {self.done}/{total} cells done", file=sys.stderr, flush=True)

    def _done(self) -> int:
        return sum(t.state == TrialState.COMPLETE for t in _latest_attempts(self.study).values())

    def update(self) -> None:
        done = self._done()
        if done != self.done:
            if self.tty:
                self.bar.update(done - self.done)
            else:
                print(f"  {done}/{self.total} cells done", file=sys.stderr, flush=True)
            self.done = done

    def close(self) -> None:
        self.update()
        if self.tty:
            self.bar.close()


def _latest_attempts(study: optuna.Study) -> dict[str, FrozenTrial]:
    """Each cell's latest trial (a retry supersedes the attempt it retries)."""
    latest: dict[str, FrozenTrial] = {}
    for trial in study.get_trials(deepcopy=False):
        if "cell" in trial.user_attrs:
            latest[trial.user_attrs["cell"]["key"]] = trial
    return latest


# --- reading a sweep ------------------------------------------------------------------------------

CELL_STATES = {TrialState.COMPLETE: "done", TrialState.RUNNING: "running", TrialState.WAITING: "pending",
               TrialState.FAIL: "failed"}


@dataclass
class SweepStatus:
    name: str
    benchmark: str
    source: str
    steps: int
    counts: dict[str, dict[str, int]]          # method -> state -> cells
    cells_per_hour: float | None
    eta_s: float | None
    runs: list[dict[str, Any]]
    configs: list[dict[str, Any]] = field(default_factory=list)
    baseline: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def text(self) -> str:
        lines = [f"sweep {self.name}: {self.benchmark}, config {self.source}, {self.steps} steps per cell"]
        for method, counts in self.counts.items():
            lines.append(f"  {method:<9} " + ", ".join(f"{state} {n}" for state, n in counts.items()))
        if self.cells_per_hour:
            eta = f", ETA {datetime.timedelta(seconds=round(self.eta_s))}" if self.eta_s else ""
            lines.append(f"  throughput {self.cells_per_hour:.1f} cells/h{eta}")
        for run in self.runs:
            if run["state"] == "running":
                lines.append(f"  running: {run['method']} seed {run['seed']} ({run['config']}) at step "
                             f"{run.get('progress_steps') or 0}/{self.steps}")
            elif run["state"] == "failed":
                lines.append(f"  failed: {run['method']} seed {run['seed']} ({run['config']}): {run.get('error')}")
        for config in self.configs:
            if config["tuning_value"] is None:
                continue
            medians = ", ".join(f"{m} {v:.5g}" for m, v in config["test_median"].items())
            lines.append(f"  {config['label']}: tuning score {config['tuning_value']:.5g}; test-seed median "
                         f"({config['test_case']}) {medians or 'n/a (no cell done)'}")
        return "\n".join(lines)


def status(name: str, *, storage_url: str | None = None) -> SweepStatus:
    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep (see `sec-hpo study status {name}`)")
    problem = definition.problem
    latest = _latest_attempts(study)
    runs = []
    counts = {m: {"done": 0, "running": 0, "failed": 0, "pending": 0} for m in problem.methods}
    for trial in latest.values():
        cell, state = trial.user_attrs["cell"], CELL_STATES.get(trial.state, trial.state.name.lower())
        counts.setdefault(cell["method"], {}).setdefault(state, 0)
        counts[cell["method"]][state] += 1
        metrics = trial.user_attrs.get("metrics", {})
        runs.append({"config": cell["config"], "method": cell["method"], "seed": cell["seed"], "state": state,
                     "metrics": {case: m["mean_reward"] for case, m in metrics.items()},
                     "progress_steps": trial.user_attrs.get("progress_steps"), "error": trial.user_attrs.get("error"),
                     "run_dir": trial.user_attrs.get("run_dir")})
    done = [t for t in latest.values() if t.state == TrialState.COMPLETE and t.datetime_start and t.datetime_complete]
    rate = eta = None
    if done:
        # the cells of a batch (engine batched) share their batch's time
        busy_s = sum((t.datetime_complete - t.datetime_start).total_seconds()
                     / len(t.user_attrs.get(lease.BATCH_ATTR, [t.number])) for t in done)
        rate = 3600.0 * len(done) / max(busy_s, 1e-9) * definition.workers
        left = sum(t.state in (TrialState.RUNNING, TrialState.WAITING) for t in latest.values())
        eta = 3600.0 * left / rate if left else None
    primary = problem.primary_test_case
    configs = []
    for config in problem.configs:
        medians = {}
        for method in problem.methods:
            values = [r["metrics"][primary] for r in runs if r["config"] == config.label and r["method"] == method
                      and r["state"] == "done" and primary in r["metrics"]]
            if values:
                medians[method] = statistics.median(values)
        configs.append({"label": config.label, "tuning_value": config.tuning_value, "test_case": primary,
                        "test_median": medians})
    return SweepStatus(name, definition.benchmark, problem.source, problem.steps, counts, rate, eta,
                       sorted(runs, key=lambda r: (r["config"], r["method"], r["seed"])), configs,
                       study.user_attrs.get("baseline", {}))


def list_sweeps(*, storage_url: str | None = None) -> list[SweepStatus]:
    url = storage.resolve_url(storage_url)
    if not storage.database_exists(url):
        return []
    return [status(name, storage_url=url) for name in storage.study_names(storage.open_storage(url, read_only=True))
            if _is_sweep(url, name)]


def _is_sweep(url: str, name: str) -> bool:
    study = storage.load_study(storage.open_storage(url, read_only=True), name)
    return study.user_attrs.get("definition", {}).get("method") == "sweep"


@dataclass
class SweepResults:
    """Everything the report stage needs from a sweep: one row per cell and the baseline."""

    name: str
    definition: StudyDefinition
    cells: Any                                   # pandas DataFrame
    baseline: dict[str, dict[str, Any]]          # test case -> baseline summary


def results(name: str, *, storage_url: str | None = None) -> SweepResults:
    """Per cell: config, method, seed, key, state, run_dir, error, progress_steps (training steps
    reached, where reported), duration_s (of the cell's latest attempt, where it ended) and
    `<test case>:<metric>` columns."""
    import pandas as pd

    study, definition = open_study(storage.resolve_url(storage_url), name, read_only=True)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep")
    rows = []
    for trial in _latest_attempts(study).values():
        cell = trial.user_attrs["cell"]
        row = {"config": cell["config"], "method": cell["method"], "seed": cell["seed"], "key": cell["key"],
               "state": CELL_STATES.get(trial.state, trial.state.name.lower()),
               "run_dir": trial.user_attrs.get("run_dir"), "error": trial.user_attrs.get("error"),
               "progress_steps": trial.user_attrs.get("progress_steps"),
               "duration_s": (trial.datetime_complete - trial.datetime_start).total_seconds()
               if trial.datetime_complete and trial.datetime_start else None}
        for case, metrics in trial.user_attrs.get("metrics", {}).items():
            row.update({f"{case}:{key}": value for key, value in metrics.items() if key != "test_case"})
        rows.append(row)
    frame = pd.DataFrame(rows).sort_values(["config", "method", "seed"]).reset_index(drop=True) if rows else pd.DataFrame()
    return SweepResults(name, definition, frame, study.user_attrs.get("baseline", {}))
