"""Run files: one agent's configuration as YAML (studies/runs/: paper_*, authors_*, small_*.yaml;
a study's best trial is written as one). Every key is optional:

    benchmark: grid          # grid | drive
    method: sec-ddpg         # sec-ddpg | ddpg
    algo: ddpg               # ddpg | td3 | sac
    steps: 5000000           # training budget N (env steps)
    seed: 3                  # optional: the run's seed (`train --seed` overrides it)
    config:                  # schema fields; the rest keep their defaults (the paper's best)
      critic_layers: 2
      critic_neurons: 64

`read_run_file(path)` validates it and returns a `RunSpec`; studies/runs/authors_*.yaml hold what
the authors' code effectively ran.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from envs.errors import InputError
from hpo.agents.rundir import RunRecord
from hpo.agents.schema import RunSpec, check_seed
from hpo.common.yamlfile import read_yaml

RUN_FILE_KEYS = ("benchmark", "method", "algo", "steps", "seed", "config")


def read_run_file(path: str | Path, **overrides: Any) -> RunSpec:
    """The RunSpec of a run file (see the module docstring) with `overrides` applied on top."""
    return load_run_file(path, **overrides)[0]


def load_run_file(path: str | Path, **overrides: Any) -> tuple[RunSpec, int | None]:
    """(RunSpec, seed or None) of a run file with `overrides` (non-None values) applied on top.

    `overrides["config"]` is merged into the file's config rather than replacing it. The seed
    is the file's optional `seed` (a study's best trial is re-trained with its own seed).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "no such file", str(path))
    data = read_yaml(path) or {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: a run file is a mapping with keys {', '.join(RUN_FILE_KEYS)}")
    unknown = sorted(set(data) - set(RUN_FILE_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown key {unknown[0]!r}; allowed: {', '.join(RUN_FILE_KEYS)}")
    config = data.get("config") or {}
    if not isinstance(config, dict):
        raise InputError(f"{path}: config must be a mapping of hyperparameters")
    spec = {k: v for k, v in data.items() if k not in ("config", "seed")}
    spec.update({k: v for k, v in overrides.items() if v is not None and k != "config"})
    config = {**config, **(overrides.get("config") or {})}
    try:
        seed = None if data.get("seed") is None else check_seed(data["seed"])
        return RunSpec(**spec, config=config), seed
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def new_run(source: str | None, flags: dict[str, Any], config: dict[str, Any],
            seed: int | None) -> tuple[RunSpec, int]:
    """(spec, seed) of a new run from `source` (None or "paper": the paper's configuration; else a
    run file), with `flags` (benchmark, method, algo, steps) and `config` (hyperparameters) on
    top; the seed is `seed`, else the file's, else 0."""
    if source in (None, "paper"):
        spec, file_seed = RunSpec(**flags, config=config), None
    else:
        spec, file_seed = load_run_file(source, **flags, config=config)
    return spec, seed if seed is not None else file_seed if file_seed is not None else 0


def resumed_run(record: RunRecord, out: Path, flags: dict[str, Any], config: dict[str, Any],
                seed: int | None) -> tuple[RunSpec, int]:
    """(spec, seed) of the run stored in `out` (its `record`); InputError for a flag that
    contradicts it. `config` values are checked against the stored config by `train`."""
    given = {**flags, "seed": seed} if seed is not None else flags
    for key, value in given.items():
        if getattr(record, key) != value:
            raise InputError(f"--resume: {out} was started with {key}={getattr(record, key)!r}, not {value!r}; "
                             f"drop --{key} or choose another --out")
    spec = RunSpec(record.benchmark, record.method, record.algo, record.steps, {**record.config, **config})
    return spec, record.seed
