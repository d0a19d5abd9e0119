"""The paper's comparison end to end at a chosen scale (`sec-hpo paper`; scales: hpo.pipelines.scales).

Per benchmark: (tuning, with a scale's `tune`: one HPO study per method, each run to its budget;)
the PI baselines; a seed sweep of SEC-DDPG and DDPG, from the scale's configuration or from each
study's best trials on fresh test seeds; the report.

Resumable after a kill at any point: the studies of a benchmark are named
`paper-SCALE-BENCHMARK-METHOD` and its sweep `paper-SCALE-BENCHMARK` (SCALE: the scale file's
stem); a second call resumes the studies (a killed trial runs again with its parameters and seed),
continues the sweep (cells done are kept, killed ones run again) and rewrites the report.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from envs.errors import InputError
from envs.registry import get_benchmark
from hpo.agents import schema
from hpo.common.atomic import check_output_dir
from hpo.execution import storage
from hpo.pipelines.scales import BenchmarkScale, Scale, TuneScale, read_scale
from hpo.studies import engine as study_engine
from hpo.studies.definition import MAX_TRIALS, StudyDefinition, count, load_definition
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps.problem import check_engine
from hpo.sweeps.variants import resolve_variants
from reports.report import build_report


def sweep_name(scale: str, benchmark: str) -> str:
    return f"paper-{scale}-{benchmark}"


def study_name(scale: str, benchmark: str, method: str) -> str:
    return f"{sweep_name(scale, benchmark)}-{method}"


def default_storage(out: Path) -> str:
    return f"sqlite:///{(out / 'sec_hpo.db').resolve()}"


def tuning_studies(scale: Scale, benchmark: str) -> dict[str, StudyDefinition]:
    """{study name: definition} of the benchmark's `tune` studies, checked to be one per method on
    the benchmark, with one budget and algorithm (a fair comparison needs both alike)."""
    entry, field = scale.benchmarks[benchmark], f"{scale.path}: benchmarks.{benchmark}.tune"
    definitions = [load_definition(path) for path in entry.tune.studies]
    for path, definition in zip(entry.tune.studies, definitions):
        if definition.benchmark != benchmark or definition.method not in schema.METHODS:
            raise InputError(f"{field}.studies: {path} is a {definition.benchmark} {definition.method} study; "
                             f"the {benchmark} entry needs agent studies of the {benchmark} benchmark")
    methods = [definition.method for definition in definitions]
    if len(set(methods)) < len(methods):
        raise InputError(f"{field}.studies: one study per method, got {', '.join(methods)}")
    for key in ("budget_steps", "algo"):
        if len({getattr(definition.problem, key) for definition in definitions}) > 1:
            raise InputError(f"{field}.studies: the studies differ in {key}; tune every method with the same")
    return {study_name(scale.name, benchmark, d.method): d for d in definitions}


def sweep_source(scale: Scale, benchmark: str) -> str:
    """What the benchmark's sweep trains: the scale's configuration, or each study's best trials."""
    entry = scale.benchmarks[benchmark]
    if entry.tune is None:
        return entry.config
    return "+".join(f"study:{name}#{entry.tune.top}" for name in tuning_studies(scale, benchmark))


def check(scale: Scale, benchmarks: list[str], storage_url: str, engine: str | None = None,
          batch_size: int | None = None) -> None:
    """Every check of every benchmark's studies and sweep before the first one trains."""
    for benchmark in benchmarks:
        if benchmark not in scale.benchmarks:
            raise InputError(f"--benchmark {benchmark}: scale {scale.name} has no {benchmark} entry; it has "
                             f"{', '.join(scale.benchmarks)}")
        entry, field = scale.benchmarks[benchmark], f"{scale.path}: benchmarks.{benchmark}"
        for method in entry.methods:
            schema.check_choice(f"{field}.methods", method, schema.METHODS)
        try:
            schema.parse_seeds(entry.seeds)
        except InputError as exc:
            raise InputError(f"{field}.seeds: {exc}") from None
        if entry.tune is None:
            source = resolve_variants(entry.config, benchmark, list(entry.methods), storage_url)
            if source.benchmark not in (None, benchmark):
                raise InputError(f"{field}.config: {entry.config} is a {source.benchmark} configuration")
            algo = source.algo
        else:
            algo = next(iter(tuning_studies(scale, benchmark).values())).problem.algo
        if engine is not None or batch_size is not None:
            check_engine(engine, batch_size, benchmark, algo)
        names = get_benchmark(benchmark).test_case_names()
        for case in entry.test_cases:
            if case not in names:
                raise InputError(f"{field}.test_cases: unknown {benchmark} test case {case!r}; "
                                 f"choose from {', '.join(names)}")


def reproduce(scale_name: str, benchmarks: list[str], out: str | Path, *, workers: int | None = None,
              storage_url: str | None = None, progress: bool = True, engine: str | None = None,
              batch_size: int | None = None, device: str = "cpu", trials: int | None = None) -> dict[str, Path]:
    """Tune (where the scale says so), sweep and report every benchmark of `benchmarks` at the
    scale; {benchmark: index.html}. `trials` sets every tuning study's budget of finished trials
    (None: each study file's own), the same for both methods, so a machine can size the tuning.
    `engine` and `batch_size` are the sweeps' (hpo.sweeps.engine.run;
    None: as stored, new sweeps sb3; a study trains with its own file's engine); the workers train
    on the torch `device`."""
    scale = read_scale(scale_name)
    out = check_output_dir("--out", out)
    if workers is not None and not 1 <= workers <= 4096:
        raise InputError(f"--workers {workers} must be in [1, 4096]")
    if trials is not None:
        untuned = [b for b in benchmarks if scale.benchmarks.get(b) is not None and scale.benchmarks[b].tune is None]
        if untuned:
            raise InputError(f"--trials: scale {scale.name} tunes nothing on {', '.join(untuned)} (no tune entry)")
        count("--trials", trials, 1, MAX_TRIALS)
    url = storage.resolve_url(storage_url) if storage_url else default_storage(out)
    check(scale, benchmarks, url, engine, batch_size)
    out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for j, benchmark in enumerate(benchmarks, 1):
        entry, name = scale.benchmarks[benchmark], sweep_name(scale.name, benchmark)
        print(f"== {benchmark} ({j}/{len(benchmarks)}), scale {scale.name}: {scale.description}", flush=True)
        if entry.tune is not None:
            _tune(scale, benchmark, url, workers or scale.workers, device, trials)
        status = _sweep(scale, benchmark, entry, url, out, workers=workers or scale.workers, progress=progress,
                        engine=engine, batch_size=batch_size, device=device)
        print(_baseline_text(status.baseline) + "\n" + status.text(), flush=True)
        print(f"   report of {name} (re-evaluates the best agents from their saved models)", flush=True)
        reports[benchmark] = build_report(name, out / benchmark, storage_url=url)
        print(f"   report: {reports[benchmark]}", flush=True)
    return reports


def _tune(scale: Scale, benchmark: str, url: str, workers: int, device: str, trials: int | None = None) -> None:
    """Run each method's study to its budget (`trials`, else its file's; launch, or resume what an
    earlier call began)."""
    studies = tuning_studies(scale, benchmark)
    tune: TuneScale = scale.benchmarks[benchmark].tune
    for k, ((name, definition), path) in enumerate(zip(studies.items(), tune.studies), 1):
        budget = trials or definition.trials
        print(f"   tuning {k}/{len(studies)}: study {name} ({definition.method}, {budget} trials of "
              f"{definition.problem.budget_steps} steps x {definition.objective.seeds_per_trial} seeds, "
              f"engine {definition.problem.engine}, {workers} workers; trials finished before are kept)", flush=True)
        if storage.study_exists(url, name):
            status = study_engine.resume(name, storage_url=url, workers=workers, definition_path=path, device=device,
                                         trials=trials)
        else:
            status = study_engine.launch(path, name=name, storage_url=url, workers=workers, device=device,
                                         trials=trials)
        print(status.text(), flush=True)


def _sweep(scale: Scale, benchmark: str, entry: BenchmarkScale, url: str, out: Path, **options: Any):
    name, source = sweep_name(scale.name, benchmark), sweep_source(scale, benchmark)
    seeds = len(schema.parse_seeds(entry.seeds))
    what = (f"each study's {entry.tune.top} best trials" if entry.tune is not None
            else f"{', '.join(entry.methods)} from {entry.config}")
    print(f"   PI baselines on {', '.join(entry.test_cases) or 'every test case'}, stored once in sweep {name}\n"
          f"   sweep {name}: {what} x seeds {entry.seeds} ({seeds} seeds, {options['workers']} workers); "
          "cells done before are kept", flush=True)
    return sweep_engine.run(source=source, benchmark=benchmark,
                            methods=None if entry.tune is not None else list(entry.methods), seeds=entry.seeds,
                            steps=entry.steps, name=name, test_cases=list(entry.test_cases) or None,
                            storage_url=url, root=out / "runs" / name, **options)


def _baseline_text(baseline: dict[str, dict[str, Any]]) -> str:
    return "\n".join(f"  PI on {case}: mean reward {values['mean_reward']:.5g}" for case, values in baseline.items())
