"""The one list of benchmarks. Entries are "module:attribute" paths, imported on first use, so
listing the names imports no benchmark; a new benchmark is its package plus one line here."""
from __future__ import annotations

from typing import Any

from envs.benchmark import Benchmark, resolve
from envs.errors import InputError

_BENCHMARKS: dict[str, str | Benchmark] = {
    "grid": "envs.grid.benchmark:BENCHMARK",
    "drive": "envs.drive.benchmark:BENCHMARK",
}


def benchmark_names() -> tuple[str, ...]:
    return tuple(_BENCHMARKS)


def register_benchmark(name: str, benchmark: str | Benchmark) -> None:
    """Add (or replace) benchmark `name`: a Benchmark or its "module:attribute" path."""
    _BENCHMARKS[name] = benchmark


def get_benchmark(name: str) -> Benchmark:
    if name not in _BENCHMARKS:
        raise InputError(f"unknown benchmark {name!r}; choose one of {', '.join(_BENCHMARKS)}")
    benchmark = _BENCHMARKS[name] = resolve(_BENCHMARKS[name])
    return benchmark


def get_test_case(benchmark: str, name: str, **options: Any):
    """Shorthand for get_benchmark(benchmark).test_case(name, **options)."""
    return get_benchmark(benchmark).test_case(name, **options)
