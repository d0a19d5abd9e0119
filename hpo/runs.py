"""What a training run directory holds (`RunRecord`, `RunDirectory`) and how runs are named.

A run directory holds
    config.json      the run record (`RunRecord`): benchmark, method, algo, seed, steps, resolved
                     config, package versions, git revision, torch threads, device, creation time
                     (written once, at the start)
    status.json      steps done, finished, wall time, env steps/s (rewritten at each checkpoint)
    curve.csv/.parquet  one row per finished training episode (hpo.training.LearningCurve)
    model.zip        the trained agent (at the end)
    checkpoint/      model + replay buffer + RNG, noise, env and curve state, every
                     `checkpoint_every` steps; a resumed run continues from it exactly and it is
                     deleted when the run finishes

Training writes it, evaluation reads it back (`read_run_record`), and so will seed sweeps.
"""
from __future__ import annotations

import json
import pickle
import random
import shutil
import sys
import warnings
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import cloudpickle
import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.errors import InputError
from hpo import agents, schema

VERSIONED_PACKAGES = ("torch", "stable-baselines3", "gymnasium", "numpy", "optuna", "pandas",
                      "gym-electric-motor")


def run_id(spec: schema.RunSpec, seed: int) -> str:
    """The one rule for run names, e.g. 'grid-sec-ddpg-ddpg-seed3' (benchmark-method-algo-seed)."""
    return f"{spec.benchmark}-{spec.method}-{spec.algo}-seed{seed}"


def check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed = {seed!r} must be an integer >= 0")
    return int(seed)


def package_versions() -> dict[str, str]:
    versions = {"python": sys.version.split()[0]}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_revision(repo: Path = Path(__file__).resolve().parents[1]) -> str:
    """HEAD's commit, read from .git directly (no git binary needed); 'unknown' outside a repo."""
    git = repo / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        if (git / ref).is_file():
            return (git / ref).read_text().strip()
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        pass
    return "unknown"


@dataclass(frozen=True)
class RunRecord:
    """config.json: the run's specification and seed, and where and with what it was trained.

    The field order is the file's key order.
    """

    benchmark: str
    method: str
    algo: str
    seed: int
    steps: int
    config: dict[str, Any]          # complete: every field of the schema for method/algo
    versions: dict[str, str]
    git_revision: str
    torch_threads: int
    device: str
    created_utc: str

    @classmethod
    def new(cls, spec: schema.RunSpec, *, seed: int, torch_threads: int, device: str) -> RunRecord:
        """The record of a run starting now, from this checkout and these packages."""
        return cls(spec.benchmark, spec.method, spec.algo, check_seed(seed), spec.steps, dict(spec.config),
                   package_versions(), git_revision(), torch_threads, device,
                   datetime.now(timezone.utc).isoformat(timespec="seconds"))

    @property
    def spec(self) -> schema.RunSpec:
        return schema.RunSpec(self.benchmark, self.method, self.algo, self.steps, dict(self.config))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Any, source: str = "config.json") -> RunRecord:
        """The record in `data` (a parsed config.json); InputError naming `source` if it is not one."""
        keys = [f.name for f in fields(cls)]
        if not isinstance(data, dict):
            raise InputError(f"{source}: a run record is a JSON object with keys {', '.join(keys)}")
        missing = [key for key in keys if key not in data]
        if missing:
            raise InputError(f"{source}: incomplete run record, {missing[0]!r} is missing")
        try:
            spec = schema.RunSpec(data["benchmark"], data["method"], data["algo"], data["steps"],
                                  data["config"])
            # a stored config is complete: a field filled with today's default would not be what ran
            absent = sorted(set(spec.config) - set(data["config"]))
            if absent:
                raise InputError(f"config lacks {absent[0]!r}")
            seed = check_seed(data["seed"])
            threads = data["torch_threads"]
            if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
                raise InputError(f"torch_threads = {threads!r} must be an integer >= 1")
            for key in ("git_revision", "device", "created_utc"):
                if not isinstance(data[key], str):
                    raise InputError(f"{key} = {data[key]!r} must be a string")
            if not isinstance(data["versions"], dict):
                raise InputError("versions must be a mapping of package names to versions")
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None
        return cls(spec.benchmark, spec.method, spec.algo, seed, spec.steps, spec.config, data["versions"],
                   data["git_revision"], threads, data["device"], data["created_utc"])


def read_run_record(run_dir: str | Path) -> RunRecord:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(2, "no such file (not a training run directory)", str(path))
    try:
        data = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{path}: not valid JSON (a damaged run record)") from None
    return RunRecord.from_json(data, str(path))


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


class RunDirectory:
    """The files of one run (module docstring): record, status, curve, model, checkpoint."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.model_path = self.path / "model.zip"

    def exists(self) -> bool:
        return (self.path / "config.json").is_file()

    def create(self, record: RunRecord) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        _write_json(self.path / "config.json", record.to_json())

    def check_same_run(self, spec: schema.RunSpec, seed: int) -> None:
        """InputError unless the stored run has this specification and seed (a resume must)."""
        stored = read_run_record(self.path)
        for key in ("benchmark", "method", "algo", "seed", "steps", "config"):
            value = seed if key == "seed" else getattr(spec, key)
            if getattr(stored, key) != value:
                what = "config" if key == "config" else f"{key}={getattr(stored, key)!r}"
                raise InputError(f"--resume: {self.path} was started with a different {what}; "
                                 f"resume with the same settings or choose another --out")

    def finished(self) -> bool:
        status = self.path / "status.json"
        return status.is_file() and json.loads(status.read_text())["finished"]

    def read_curve(self) -> pd.DataFrame:
        return pd.read_csv(self.path / "curve.csv")

    def write_progress(self, curve: pd.DataFrame, status: dict[str, Any]) -> None:
        curve.to_csv(self.path / "curve.csv", index=False)
        curve.to_parquet(self.path / "curve.parquet", index=False)
        _write_json(self.path / "status.json", status)

    def finish(self, model: OffPolicyAlgorithm, curve: pd.DataFrame, status: dict[str, Any]) -> None:
        model.save(self.model_path)
        self.write_progress(curve, status)
        for name in ("checkpoint", "checkpoint.old", "checkpoint.tmp"):
            shutil.rmtree(self.path / name, ignore_errors=True)

    def checkpoint_dir(self) -> Path | None:
        # "checkpoint.old" is the only one left if a run died between the renames in save_checkpoint
        for name in ("checkpoint", "checkpoint.old"):
            if (self.path / name / "state.pkl").is_file():
                return self.path / name
        return None

    def save_checkpoint(self, model: OffPolicyAlgorithm, curve_state: dict[str, Any], wall_s: float) -> None:
        """Model, replay buffer and the rest of the state, written aside and then swapped in."""
        tmp, final, old = (self.path / name for name in ("checkpoint.tmp", "checkpoint", "checkpoint.old"))
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        try:
            env = cloudpickle.dumps(model.get_env().envs[0])
        except Exception as exc:  # a plant that cannot be pickled resumes with a fresh episode
            warnings.warn(f"checkpoint without the env state ({exc.__class__.__name__}: {exc})")
            env = None
        noise = model.action_noise
        state = {
            "rng": {"numpy": np.random.get_state(), "torch": torch.get_rng_state(), "python": random.getstate()},
            "noise": None if noise is None else noise.noise_prev.copy(),
            "curve": curve_state,
            "env": env,
            "wall_s": wall_s,
        }
        with open(tmp / "state.pkl", "wb") as f:
            pickle.dump(state, f)
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def load_checkpoint(self, algo: str, seed: int, device: str,
                        fresh_env: Callable[[], gym.Env]) -> tuple[OffPolicyAlgorithm, dict[str, Any]] | None:
        """(model with its env and replay buffer, saved state), or None without a checkpoint.

        `fresh_env()` builds the training env when the checkpoint holds none. The caller restores
        the RNG, noise and curve state from the saved state."""
        ckpt = self.checkpoint_dir()
        if ckpt is None:
            return None
        with open(ckpt / "state.pkl", "rb") as f:
            state = pickle.load(f)
        env = pickle.loads(state["env"]) if state["env"] is not None else fresh_env()
        model = agents.ALGO_CLASSES[algo].load(ckpt / "model.zip", env=env, device=device,
                                               force_reset=state["env"] is None)
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        if state["env"] is None:
            # load() re-seeded the env with the run's seed: draw episodes not seen yet instead
            model.get_env().seed(seed + model.num_timesteps)
        return model, state
