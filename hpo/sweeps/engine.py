"""Seed sweeps: seeds x methods (x variants) trained from one source, every agent scored on every
test case of its benchmark, everything stored — `sec-hpo sweep run|resume|worker`.

A sweep is an Optuna study (same storage, leases, workers and fingerprint as the HPO studies)
whose problem is hpo.sweeps.problem.SweepProblem and whose trials are the enqueued cells
(hpo.sweeps.cell trains them). The variants come from the source (hpo.sweeps.variants): the
paper's configuration, a run file or the best trials of a study, whose tuning seeds are refused as
test seeds unless `allow_tuning_seeds`.

Running a sweep again with the same name and source adds the cells of new seeds and runs what is
not done; a different configuration under an existing name is refused.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import optuna
from optuna.trial import TrialState

from envs.errors import InputError
from envs.registry import get_benchmark
from hpo.agents import schema
from hpo.common.atomic import check_output_dir
from hpo.execution import lease, storage
from hpo.execution.executors import get_executor
from hpo.studies.definition import StudyDefinition
from hpo.studies.engine import run as run_study
from hpo.studies.engine import serve as serve_study
from hpo.studies.fingerprint import describe_changes, fingerprint, fingerprint_parts
from hpo.studies.store import open_study, store_definition
from hpo.sweeps.problem import SweepProblem, check_engine
from hpo.sweeps.results import SweepStatus, latest_attempts, status
from hpo.sweeps.variants import VariantSource, resolve_variants

DEFAULT_ROOT = Path("runs") / "sweeps"
MAX_CELLS = 1_000_000
MAX_WORKERS = 4096


def run(*, source: str = "paper", benchmark: str | None = None, methods: list[str] | None = None,
        seeds: str | list[int], steps: int | None = None, workers: int = 1, name: str,
        test_cases: list[str] | None = None, storage_url: str | None = None, root: str | Path | None = None,
        allow_tuning_seeds: bool = False, executor: str = "local", scheduler: str | None = None,
        progress: bool = True, create_only: bool = False, engine: str | None = None,
        batch_size: int | None = None, device: str = "cpu") -> SweepStatus:
    """Create sweep `name` from `source` (or add new seeds to it) and train its cells that are not
    done (`create_only`: only create and enqueue; `resume` or workers train them later) on the
    torch `device`. `engine` and `batch_size` (None: the sweep's, for a new one sb3 and 8) become
    the sweep's settings. Everything is checked before anything is written."""
    name = storage.check_study_name(name)
    methods = list(dict.fromkeys(methods or []))
    for method in methods:
        schema.check_choice("--methods", method, schema.METHODS)
    seed_list = schema.parse_seeds(seeds) if isinstance(seeds, str) else [int(s) for s in seeds]
    url = storage.resolve_url(storage_url)
    variants = resolve_variants(source, benchmark, methods, url)
    methods = methods or list(variants.methods) or list(schema.METHODS)
    benchmark = benchmark or variants.benchmark or "grid"
    if variants.benchmark not in (None, benchmark):
        raise InputError(f"--benchmark {benchmark}: --config {source} is a {variants.benchmark} configuration")
    steps = _check_request(variants, source, benchmark, steps, seed_list, allow_tuning_seeds, workers)
    cases = _test_cases(benchmark, test_cases)
    storage.check_writable(url)
    get_executor(executor, scheduler)

    existing = storage.study_exists(url, name)
    study, stored = open_study(url, name) if existing else (None, None)
    if stored is not None and stored.method != "sweep":
        raise InputError(f"{name!r} is a {stored.method} study, not a sweep; pick another --name")
    if stored is not None:
        root = stored.problem.root
        engine = engine if engine is not None else stored.problem.engine
        batch_size = batch_size if batch_size is not None else stored.problem.batch_size
    settings = check_engine(engine, batch_size, benchmark, variants.algo)
    _check_executor(settings["engine"], executor)
    problem = SweepProblem(algo=variants.algo, steps=steps, methods=tuple(methods),
                           seeds=tuple(dict.fromkeys([*(stored.problem.seeds if stored else ()), *seed_list])),
                           variants=variants.variants, test_cases=tuple(cases),
                           root=str(check_output_dir("--root", root if root is not None else DEFAULT_ROOT / name)),
                           source=source, tuning_seeds=variants.tuning_seeds, benchmark=benchmark, **settings)
    cells = len(problem.specs) * len(problem.seeds)
    if cells == 0:
        raise InputError(f"--config {source}: no configuration for {', '.join(methods)}")
    if cells > MAX_CELLS:
        raise InputError(f"{cells} cells: at most {MAX_CELLS} per sweep")
    definition = StudyDefinition(benchmark, "sweep", problem, trials=cells, workers=workers)
    if stored is not None:
        _check_same_sweep(study, name, definition, seed_list, stored.problem.seeds)
    else:
        study = storage.create_study(storage.open_storage(url, create=True), name)
    store_definition(study, definition, source, {"workers": workers})
    enqueue_cells(study, definition)
    if create_only:
        return status(name, storage_url=url, definition=definition)
    return _run(url, name, definition, executor=executor, scheduler=scheduler, progress=progress, device=device)


def _check_request(variants: VariantSource, source: str, benchmark: str, steps: int | None, seeds: list[int],
                   allow_tuning_seeds: bool, workers: int) -> int:
    """The budget per cell; InputError for a request the sweep cannot honour."""
    steps = steps if steps is not None else variants.steps
    if steps is None:
        raise InputError("--steps: the paper's configuration has no budget of its own here; give --steps N")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InputError(f"--steps {steps!r} must be an integer >= 1")
    tuned = sorted(set(seeds) & set(variants.tuning_seeds))
    if tuned and not allow_tuning_seeds:
        raise InputError(f"--seeds: seed {tuned[0]} was a tuning seed of {source}"
                         f"{f' (and {len(tuned) - 1} more)' if len(tuned) > 1 else ''}; test on fresh seeds, or pass "
                         "--allow-tuning-seeds")
    if workers < 1 or workers > MAX_WORKERS:
        raise InputError(f"--workers {workers} must be in [1, {MAX_WORKERS}]")
    return steps


def _test_cases(benchmark: str, names: list[str] | None) -> list[str]:
    known = get_benchmark(benchmark).test_case_names()
    cases = list(dict.fromkeys(names or known))
    for case in cases:
        if case not in known:
            raise InputError(f"--testcases: unknown {benchmark} test case {case!r}; choose from {', '.join(known)}")
    return cases


def _check_same_sweep(study: optuna.Study, name: str, definition: StudyDefinition, seeds: list[int],
                      stored_seeds: tuple[int, ...]) -> None:
    if fingerprint(definition) != study.user_attrs.get("fingerprint"):
        changes = describe_changes(study.user_attrs.get("fingerprint_parts", {}), fingerprint_parts(definition))
        overlap = sorted(set(seeds) & set(stored_seeds))
        raise InputError(f"sweep {name!r} exists with a different configuration ({changes})"
                         + (f"; seeds {_seed_text(overlap)} would be trained twice" if overlap else "")
                         + "; pick another --name")


def _check_executor(engine: str, executor: str) -> None:
    if engine != "sb3" and executor != "local":
        raise InputError(f"--executor {executor}: engine {engine} trains a batch of cells in one worker process; "
                         "use --executor local or --engine sb3")


def _seed_text(seeds: list[int]) -> str:
    return ", ".join(map(str, seeds[:5])) + (f" and {len(seeds) - 5} more" if len(seeds) > 5 else "")


def enqueue_cells(study: optuna.Study, definition: StudyDefinition) -> int:
    """Enqueue every cell of the definition that the sweep does not hold yet; returns how many."""
    known = {t.user_attrs["cell"]["key"] for t in study.get_trials(deepcopy=False) if "cell" in t.user_attrs}
    added = 0
    for cell in definition.problem.cells():
        if cell.key not in known:
            study.enqueue_trial({}, user_attrs={"cell": cell.attrs(), "seed": cell.seed})
            added += 1
    return added


def resume(name: str, *, storage_url: str | None = None, workers: int | None = None, executor: str = "local",
           scheduler: str | None = None, progress: bool = True, engine: str | None = None,
           batch_size: int | None = None, device: str = "cpu") -> SweepStatus:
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
    if workers is not None and (workers < 1 or workers > MAX_WORKERS):
        raise InputError(f"--workers {workers} must be in [1, {MAX_WORKERS}]")
    changed = dataclasses.replace(definition, workers=workers if workers is not None else definition.workers,
                                  problem=dataclasses.replace(problem, **settings))
    if changed != definition:
        store_definition(study, changed, study.user_attrs.get("source"), {"workers": changed.workers})
    for trial in latest_attempts(study).values():
        if trial.state == TrialState.FAIL:
            why = trial.user_attrs.get("error", trial.user_attrs.get("fail_reason", "failure"))
            lease.requeue(study, trial, policy=definition.lease, reason=f"sweep resume after: {why}"[:300])
    return _run(url, name, changed, executor=executor, scheduler=scheduler, progress=progress, device=device)


def serve(name: str, *, storage_url: str | None = None, index: int = 0, device: str = "cpu") -> SweepStatus:
    """Train cells of sweep `name` in this process until none are queued (`sweep worker`)."""
    url = storage.resolve_url(storage_url)
    study, definition = _open_sweep(url, name)
    _store_baseline(study, definition)
    serve_study(url, name, index=index, device=device, definition=definition)
    return status(name, storage_url=url, definition=definition)


def _open_sweep(url: str, name: str) -> tuple[optuna.Study, StudyDefinition]:
    study, definition = open_study(url, name)
    if definition.method != "sweep":
        raise InputError(f"{name!r} is a {definition.method} study, not a sweep (see `sec-hpo study status {name}`)")
    return study, definition


def _run(url: str, name: str, definition: StudyDefinition, *, executor: str, scheduler: str | None, progress: bool,
         device: str) -> SweepStatus:
    study, _ = open_study(url, name, definition=definition)
    _store_baseline(study, definition)
    bar = _Progress(study, len(definition.problem.cells()), name) if progress else None
    try:
        run_study(url, name, executor=executor, scheduler=scheduler, on_tick=bar.update if bar else None,
                  device=device, definition=definition)
    finally:
        if bar:
            bar.close()
    return status(name, storage_url=url, definition=definition)


def _store_baseline(study: optuna.Study, definition: StudyDefinition) -> None:
    """The benchmark's baseline (PI) on every test case of the sweep, once per sweep."""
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
        return sum(t.state == TrialState.COMPLETE for t in latest_attempts(self.study).values())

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
