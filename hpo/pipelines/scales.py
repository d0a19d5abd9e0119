"""Scales of the paper pipeline (`sec-hpo paper --scale`): YAML files, shipped ones
(studies/paper/NAME.yaml, `--scale NAME`) or a user's own (`--scale FILE.yaml`); experiments are data.

    description: one line
    workers: 2                          # worker processes (--workers overrides)
    benchmarks:
      grid:
        config: runs/small_grid_sec.yaml   # `paper`, or a run file beside the scale file or in studies/
        methods: [sec-ddpg, ddpg]
        seeds: 100-107                      # test seeds, as `sweep run --seeds`
        steps: 50000                        # training steps per agent
        test_cases: [steady-state, load-steps, validation]
      drive:
        tune:                               # instead of config, methods and steps: tune each method first
          studies: [search/equal_drive_sec.yaml, search/equal_drive_ddpg.yaml]   # one study per method
          top: 3                            # then re-validate each study's K best trials on `seeds`
        seeds: 100-107
        test_cases: [steady-state, references]

With `tune`, each study definition (beside the scale file or in studies/) is tuned to its budget,
then the sweep trains each study's `top` best trials (by tuning score) on the fresh `seeds` with
the studies' training budget; the studies must train one benchmark, budget and algorithm.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from envs.errors import InputError
from hpo.common.experiments import experiments_dir
from hpo.common.yamlfile import read_yaml
from hpo.studies.parse import check_keys, count, mapping

STUDIES = experiments_dir()
SCALES = STUDIES / "paper"
MAX_TOP = 100


@dataclass(frozen=True)
class TuneScale:
    studies: tuple[str, ...]        # study definition files, one per method
    top: int = 3


@dataclass(frozen=True)
class BenchmarkScale:
    seeds: str
    test_cases: tuple[str, ...] = ()
    config: str | None = None       # `paper` or a run file path (without tune)
    methods: tuple[str, ...] = ("sec-ddpg", "ddpg")
    steps: int | None = None
    tune: TuneScale | None = None


@dataclass(frozen=True)
class Scale:
    name: str
    description: str
    workers: int
    benchmarks: dict[str, BenchmarkScale]
    path: Path


def scale_names() -> list[str]:
    return sorted(path.stem for path in SCALES.glob("*.yaml"))


def scale_path(scale: str) -> Path:
    """The file of `scale`: a shipped scale's name (studies/paper/NAME.yaml) or a YAML file's path."""
    if scale.endswith((".yaml", ".yml")):
        path = Path(scale)
        if not path.is_file():
            raise InputError(f"--scale {scale}: no such file")
        return path
    if scale not in scale_names():
        raise InputError(f"--scale {scale}: choose one of {', '.join(scale_names())} (files in {SCALES}) or give a "
                         "scale file (FILE.yaml)")
    return SCALES / f"{scale}.yaml"


def read_scale(scale: str) -> Scale:
    """A scale (a shipped name or a file, `scale_path`), validated; InputError naming the file and
    field. Files under `config` and `tune.studies` are looked up beside the scale file, then in the
    shipped studies/."""
    path = scale_path(scale)
    data = mapping(str(path), read_yaml(path))
    try:
        check_keys(data, ["description", "workers", "benchmarks"])
        benchmarks = {benchmark: _benchmark(benchmark, entry, path.parent)
                      for benchmark, entry in mapping("benchmarks", data.get("benchmarks")).items()}
        return Scale(path.stem, str(data.get("description", "")),
                     count("workers", data.get("workers", 1), 1, 4096), benchmarks, path)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def _benchmark(benchmark: str, entry: object, folder: Path) -> BenchmarkScale:
    field = f"benchmarks.{benchmark}"
    entry = mapping(field, entry)
    check_keys(entry, BenchmarkScale, f"{field}.")
    tuned = "tune" in entry
    needed = ("seeds",) if tuned else ("config", "seeds", "steps")
    absent = [key for key in needed if key not in entry]
    if absent:
        raise InputError(f"{field}: missing field {absent[0]}")
    both = [key for key in ("config", "methods", "steps") if tuned and key in entry]
    if both:
        raise InputError(f"{field}.{both[0]}: with tune, the studies give the methods, configurations and budget")
    return BenchmarkScale(
        seeds=str(entry["seeds"]), test_cases=tuple(entry.get("test_cases") or ()),
        config=None if tuned else _file(str(entry["config"]), folder),
        methods=tuple(entry.get("methods") or BenchmarkScale.methods),
        steps=None if tuned else count(f"{field}.steps", entry["steps"], 1),
        tune=_tune(f"{field}.tune", entry["tune"], folder) if tuned else None)


def _tune(field: str, data: object, folder: Path) -> TuneScale:
    data = mapping(field, data)
    check_keys(data, TuneScale, f"{field}.")
    studies = data.get("studies")
    if not isinstance(studies, list) or not studies or not all(isinstance(s, str) for s in studies):
        raise InputError(f"{field}.studies: a list of study definition files, one per method")
    return TuneScale(tuple(_file(study, folder) for study in studies),
                     count(f"{field}.top", data.get("top", TuneScale.top), 1, MAX_TOP))


def _file(name: str, folder: Path) -> str:
    """`paper`, or the path of a file beside the scale file, else in the shipped studies/."""
    if name == "paper":
        return name
    beside = folder / name
    return str(beside if beside.is_file() else STUDIES / name)
