"""The paper's comparison end to end at a chosen scale (`sec-hpo paper`): per benchmark the PI
baselines, a seed sweep of SEC-DDPG and DDPG from one configuration, and the report.

A scale is a YAML file studies/paper/NAME.yaml (experiments are data):

    description: one line
    workers: 2                          # worker processes (--workers overrides)
    benchmarks:
      grid:
        config: runs/small_grid_sec.yaml   # a run file relative to studies/, or `paper`
        methods: [sec-ddpg, ddpg]
        seeds: 100-107                      # test seeds, as `sweep run --seeds`
        steps: 50000                        # training steps per agent
        test_cases: [steady-state, load-steps, validation]

Resumable: the sweep of a benchmark is named `paper-SCALE-BENCHMARK` in the storage; a second call
continues it (cells done are kept, killed ones run again) and rewrites the report.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs.errors import InputError
from hpo.studies.parse import check_keys, count, mapping
from hpo.yamlfile import read_yaml

STUDIES = Path(__file__).resolve().parents[1] / "studies"
SCALES = STUDIES / "paper"


@dataclass(frozen=True)
class BenchmarkScale:
    config: str                     # `paper` or a run file path
    methods: tuple[str, ...]
    seeds: str
    steps: int
    test_cases: tuple[str, ...]


@dataclass(frozen=True)
class Scale:
    name: str
    description: str
    workers: int
    benchmarks: dict[str, BenchmarkScale]


def scale_names() -> list[str]:
    return sorted(path.stem for path in SCALES.glob("*.yaml"))


def read_scale(name: str) -> Scale:
    """studies/paper/NAME.yaml, validated; InputError naming the file and field."""
    if name not in scale_names():
        raise InputError(f"--scale {name}: choose one of {', '.join(scale_names())} (files in {SCALES})")
    path = SCALES / f"{name}.yaml"
    data = mapping(str(path), read_yaml(path))
    try:
        check_keys(data, ["description", "workers", "benchmarks"])
        benchmarks = {}
        for benchmark, entry in mapping("benchmarks", data.get("benchmarks")).items():
            entry = mapping(f"benchmarks.{benchmark}", entry)
            check_keys(entry, BenchmarkScale, f"benchmarks.{benchmark}.")
            absent = [f for f in ("config", "seeds", "steps") if f not in entry]
            if absent:
                raise InputError(f"benchmarks.{benchmark}: missing field {absent[0]}")
            config = str(entry["config"])
            benchmarks[benchmark] = BenchmarkScale(
                config if config == "paper" else str(STUDIES / config),
                tuple(entry.get("methods") or ("sec-ddpg", "ddpg")), str(entry["seeds"]),
                count(f"benchmarks.{benchmark}.steps", entry["steps"], 1), tuple(entry.get("test_cases") or ()))
        return Scale(name, str(data.get("description", "")), count("workers", data.get("workers", 1), 1, 4096),
                     benchmarks)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def sweep_name(scale: str, benchmark: str) -> str:
    return f"paper-{scale}-{benchmark}"


def default_storage(out: Path) -> str:
    return f"sqlite:///{(out / 'sec_hpo.db').resolve()}"


def check(scale: Scale, benchmarks: list[str], storage_url: str, engine: str | None = None,
          batch_size: int | None = None) -> None:
    """Every check of every benchmark's sweep before the first one trains."""
    from envs.registry import get_benchmark
    from hpo import schema, sweeps
    from hpo.studies.sweep_problem import check_engine

    for benchmark in benchmarks:
        if benchmark not in scale.benchmarks:
            raise InputError(f"--benchmark {benchmark}: scale {scale.name} has no {benchmark} entry; it has "
                             f"{', '.join(scale.benchmarks)}")
        entry, field = scale.benchmarks[benchmark], f"{SCALES / scale.name}.yaml: benchmarks.{benchmark}"
        for method in entry.methods:
            schema.check_choice(f"{field}.methods", method, schema.METHODS)
        try:
            sweeps.parse_seeds(entry.seeds)
        except InputError as exc:
            raise InputError(f"{field}.seeds: {exc}") from None
        source = sweeps.resolve_config(entry.config, benchmark, list(entry.methods), storage_url)
        if source.benchmark not in (None, benchmark):
            raise InputError(f"{field}.config: {entry.config} is a {source.benchmark} configuration")
        if engine is not None or batch_size is not None:
            check_engine(engine, batch_size, benchmark, source.algo)
        names = get_benchmark(benchmark).test_case_names()
        for case in entry.test_cases:
            if case not in names:
                raise InputError(f"{field}.test_cases: unknown {benchmark} test case {case!r}; "
                                 f"choose from {', '.join(names)}")


def reproduce(scale_name: str, benchmarks: list[str], out: str | Path, *, workers: int | None = None,
              storage_url: str | None = None, progress: bool = True, engine: str | None = None,
              batch_size: int | None = None) -> dict[str, Path]:
    """Sweep and report every benchmark of `benchmarks` at the scale; {benchmark: index.html}.
    `engine` and `batch_size` are the sweeps' (hpo.sweeps.run; None: as stored, new sweeps sb3)."""
    from hpo import storage, sweeps
    from reports.report import build_report

    scale = read_scale(scale_name)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    if workers is not None and not 1 <= workers <= 4096:
        raise InputError(f"--workers {workers} must be in [1, 4096]")
    url = storage.resolve_url(storage_url) if storage_url else default_storage(out)
    check(scale, benchmarks, url, engine, batch_size)
    out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for j, benchmark in enumerate(benchmarks, 1):
        entry, name = scale.benchmarks[benchmark], sweep_name(scale.name, benchmark)
        cells = len(entry.methods) * len(sweeps.parse_seeds(entry.seeds))
        print(f"== {benchmark} ({j}/{len(benchmarks)}), scale {scale.name}: {scale.description}\n"
              f"   1. PI baselines on {', '.join(entry.test_cases) or 'every test case'}, stored once in sweep {name}\n"
              f"   2. sweep {name}: {cells} cells ({', '.join(entry.methods)} x seeds {entry.seeds}, "
              f"{entry.steps} steps each, {workers or scale.workers} workers); cells done before are kept",
              flush=True)
        status = sweeps.run(config=entry.config, benchmark=benchmark, methods=list(entry.methods),
                            seeds=entry.seeds, steps=entry.steps, workers=workers or scale.workers, name=name,
                            test_cases=list(entry.test_cases) or None, storage_url=url,
                            root=out / "runs" / name, progress=progress, engine=engine, batch_size=batch_size)
        print(_baseline_text(status.baseline) + "\n" + status.text(), flush=True)
        print(f"   3. report of {name} (re-evaluates the best agents from their saved models)", flush=True)
        reports[benchmark] = build_report(name, out / benchmark, storage_url=url)
        print(f"   report: {reports[benchmark]}", flush=True)
    return reports


def _baseline_text(baseline: dict[str, dict[str, Any]]) -> str:
    return "\n".join(f"  PI on {case}: mean reward {values['mean_reward']:.5g}" for case, values in baseline.items())
