"""What a training run directory holds (`RunRecord`, `RunDirectory`) and how runs are named.

A run directory holds
    config.json      the run record (`RunRecord`): benchmark, method, algo, seed, steps, resolved
                     config, package versions, git revision, torch threads, device, creation time
                     (written once, at the start)
    status.json      steps done, finished, wall time, env steps/s (rewritten at each checkpoint)
    curve.csv/.parquet  one row per training episode (hpo.training.LearningCurve)
    eval.csv         the periodic evaluations of `train --eval-every` (hpo.training.EVAL_COLUMNS)
    model.zip        the trained agent (SB3's format, written at the end; loaded by rebuilding
                     the network from config.json and reading only its weights)
    checkpoint/      weights.pt (torch state dicts), replay_buffer.npz, arrays.npz and state.json
                     (counters, RNG, noise, env and curve state), every `checkpoint_every` steps;
                     a resumed run continues from it exactly and it is deleted when the run finishes
    lock             who writes the directory (pid and host); locked while `train` runs

Nothing in a run directory is unpickled: a crafted file cannot run code when it is loaded.
Files are written to a temporary name and renamed, so a kill leaves the old file or the new one.

Training writes it, evaluation reads it back (`read_run_record`), and so will seed sweeps.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pickle
import random
import shutil
import socket
import sys
import warnings
import zipfile
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import recursive_getattr

from envs.errors import InputError
from hpo import agents, envstate, schema
from hpo.atomic import write_atomic

VERSIONED_PACKAGES = ("torch", "stable-baselines3", "gymnasium", "numpy", "optuna", "pandas",
                      "gym-electric-motor")


def run_id(spec: schema.RunSpec, seed: int) -> str:
    """The one rule for run names, e.g. 'grid-sec-ddpg-ddpg-seed3' (benchmark-method-algo-seed)."""
    return f"{spec.benchmark}-{spec.method}-{spec.algo}-seed{seed}"


def package_versions() -> dict[str, str]:
    versions = {"python": sys.version.split()[0]}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_revision(repo: Path = Path(__file__).resolve().parents[1]) -> str:
    """HEAD's commit, read from .git directly (no git binary needed); 'unknown' outside a repo.

    In a linked worktree .git is a file naming the worktree's git directory, whose `commondir`
    holds the branches."""
    git = repo / ".git"
    try:
        if git.is_file():
            git = (repo / git.read_text().strip().removeprefix("gitdir: ")).resolve()
        common = (git / (git / "commondir").read_text().strip()).resolve() if (git / "commondir").is_file() else git
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        for base in (git, common):
            if (base / ref).is_file():
                return (base / ref).read_text().strip()
        for line in (common / "packed-refs").read_text().splitlines():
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
        return cls(spec.benchmark, spec.method, spec.algo, schema.check_seed(seed), spec.steps, dict(spec.config),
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
            seed = schema.check_seed(data["seed"])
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


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{path}: not valid JSON (a damaged run directory)") from None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    with write_atomic(path, "--out") as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


# the replay buffer's arrays (SB3 ReplayBuffer), saved as npz instead of SB3's pickle
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class RunDirectory:
    """The files of one run (module docstring): record, status, curve, model, checkpoint.

    One process writes a run directory at a time: `lock()` holds an exclusive lock on its file
    `lock` (which says who holds it) for the whole of training.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.model_path = self.path / "model.zip"

    def exists(self) -> bool:
        return (self.path / "config.json").is_file()

    def check_writable(self) -> None:
        """InputError unless the directory exists or can be made, and can be written."""
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"--out {self.path}: exists and is not a directory")
        existing = next(p for p in (self.path, *self.path.absolute().parents) if p.exists())
        if not existing.is_dir():
            raise InputError(f"--out {self.path}: {existing} is not a directory")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise InputError(f"--out {self.path}: {existing} is not writable")

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the run directory's writer lock; InputError naming the holder if another has it."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            handle = open(self.path / "lock", "a+")
        except OSError as exc:
            raise InputError(f"--out {self.path}: cannot write there ({exc.strerror or exc})") from None
        with handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = handle.read().strip() or "another process"
                raise InputError(f"--out {self.path} is in use by another training run ({holder}); "
                                 f"wait for it to finish or choose another --out") from None
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            handle.flush()
            yield

    def create(self, record: RunRecord) -> None:
        _write_json(self.path / "config.json", record.to_json())

    def check_same_run(self, spec: schema.RunSpec, seed: int) -> None:
        """InputError unless the stored run has this specification and seed (a resume must)."""
        stored = read_run_record(self.path)
        for key in ("benchmark", "method", "algo", "seed", "steps", "config"):
            value = seed if key == "seed" else getattr(spec, key)
            if getattr(stored, key) != value:
                if key == "config":
                    name = next(k for k in stored.config if stored.config[k] != value.get(k))
                    what = f"{name}={stored.config[name]!r}"
                else:
                    what = f"{key}={getattr(stored, key)!r}"
                raise InputError(f"--resume: {self.path} was started with a different {what}; "
                                 f"resume with the same settings or choose another --out")

    def status(self) -> dict[str, Any] | None:
        """status.json (None before the first checkpoint); InputError if it is damaged."""
        path = self.path / "status.json"
        if not path.is_file():
            return None
        status = _read_json(path)
        if not (isinstance(status, dict) and isinstance(status.get("finished"), bool)
                and isinstance(status.get("steps_done"), int)):
            raise InputError(f"{path}: not a run status (needs 'finished' true/false and 'steps_done')")
        return status

    def finished(self) -> bool:
        status = self.status()
        return status is not None and status["finished"]

    def check_finished(self) -> None:
        """InputError unless the run finished (its model.zip is then complete)."""
        if not self.finished():
            status = self.status()
            done = f"{status['steps_done']} steps done" if status else "no checkpoint yet"
            raise InputError(f"{self.path}: the run has not finished ({done}); "
                             f"continue it with `sec-hpo train --out {self.path} --resume`")

    def read_curve(self) -> pd.DataFrame:
        return pd.read_csv(self.path / "curve.csv")

    def write_progress(self, curve: pd.DataFrame, status: dict[str, Any]) -> None:
        with write_atomic(self.path / "curve.csv", "--out") as tmp:
            curve.to_csv(tmp, index=False)
        with write_atomic(self.path / "curve.parquet", "--out") as tmp:
            curve.to_parquet(tmp, index=False)
        _write_json(self.path / "status.json", status)

    def write_evaluations(self, evaluations: pd.DataFrame) -> None:
        with write_atomic(self.path / "eval.csv", "--out") as tmp:
            evaluations.to_csv(tmp, index=False)

    def finish(self, model: OffPolicyAlgorithm, curve: pd.DataFrame, status: dict[str, Any]) -> None:
        with write_atomic(self.model_path, "--out") as tmp:
            model.save(tmp)
        self.write_progress(curve, status)
        for name in ("checkpoint", "checkpoint.old", "checkpoint.tmp"):
            shutil.rmtree(self.path / name, ignore_errors=True)

    def checkpoint_dir(self) -> Path | None:
        # "checkpoint.old" is the only one left if a run died between the renames in save_checkpoint
        for name in ("checkpoint", "checkpoint.old"):
            if (self.path / name / "state.pkl").is_file():
                raise InputError(f"{self.path / name}: a pickled checkpoint of an earlier version is not "
                                 f"loaded (unpickling can run code); delete {name}/ to restart the run")
            if (self.path / name / "state.json").is_file():
                return self.path / name
        return None

    def save_checkpoint(self, model: OffPolicyAlgorithm, curve_state: dict[str, Any], wall_s: float) -> None:
        """Weights, replay buffer and the rest of the state (JSON, npz, torch tensors: nothing
        pickled), written aside and then swapped in."""
        try:
            self._write_checkpoint(model, curve_state, wall_s)
        except OSError as exc:
            raise InputError(f"--out {self.path}: cannot write the checkpoint ({exc.strerror or exc})") from None

    def _write_checkpoint(self, model: OffPolicyAlgorithm, curve_state: dict[str, Any], wall_s: float) -> None:
        tmp, final, old = (self.path / name for name in ("checkpoint.tmp", "checkpoint", "checkpoint.old"))
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        _, variables = model._get_torch_save_params()
        torch.save({"parameters": model.get_parameters(), "torch_rng": torch.get_rng_state(),
                    "variables": {name: recursive_getattr(model, name).detach() for name in variables}},
                   tmp / "weights.pt")
        buffer = model.replay_buffer
        np.savez(tmp / "replay_buffer.npz", pos=buffer.pos, full=buffer.full,
                 **{name: getattr(buffer, name) for name in BUFFER_ARRAYS})
        try:
            env_tree, env_arrays = envstate.capture(model.get_env().envs[0])
        except envstate.NotCapturable as exc:  # such a plant resumes with a fresh episode
            warnings.warn(f"checkpoint without the env state ({exc})")
            env_tree, env_arrays = None, {}
        noise = model.action_noise
        arrays = {"last_obs": model._last_obs, "last_episode_starts": model._last_episode_starts,
                  **{f"env:{key}": value for key, value in env_arrays.items()}}
        if noise is not None:
            arrays["noise_prev"] = noise.noise_prev
        np.savez(tmp / "arrays.npz", **arrays)
        name, keys, pos, has_gauss, cached = np.random.get_state()
        version, python_state, gauss = random.getstate()
        state = {
            "model": {"num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
                      "episode_num": model._episode_num,
                      "progress_remaining": model._current_progress_remaining},
            "rng": {"numpy": [name, keys.tolist(), pos, has_gauss, cached], "python": [version, list(python_state), gauss]},
            "curve": curve_state,
            "env": env_tree,
            "wall_s": wall_s,
        }
        (tmp / "state.json").write_text(json.dumps(state))
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def load_checkpoint(self, spec: schema.RunSpec, seed: int, device: str,
                        fresh_env: Callable[[], gym.Env]) -> tuple[OffPolicyAlgorithm, dict[str, Any]] | None:
        """(model with its env and replay buffer, saved state), or None without a checkpoint.

        The model is built from `spec` on `fresh_env()` and the checkpoint's data written into
        it; the env gets its saved state, or a fresh episode when the checkpoint holds none.
        The global RNGs are restored here; the caller restores the noise and curve state.
        InputError if the checkpoint is damaged.
        """
        ckpt = self.checkpoint_dir()
        if ckpt is None:
            return None
        model = agents.build_model(spec.config, fresh_env(), algo=spec.algo, seed=seed, total_steps=spec.steps,
                                   device=device)
        try:
            state = json.loads((ckpt / "state.json").read_text())
            weights = torch.load(ckpt / "weights.pt", map_location=model.device, weights_only=True)
            model.set_parameters(weights["parameters"], exact_match=True, device=model.device)
            for name, value in weights["variables"].items():
                recursive_getattr(model, name).data.copy_(value)
            buffer = model.replay_buffer
            with np.load(ckpt / "replay_buffer.npz") as stored:
                for name in BUFFER_ARRAYS:
                    getattr(buffer, name)[...] = _same_shape(stored[name], getattr(buffer, name), name)
                buffer.pos, buffer.full = int(stored["pos"]), bool(stored["full"])
            with np.load(ckpt / "arrays.npz") as stored:
                arrays = {key: stored[key] for key in stored.files}
            counters = state["model"]
            model.num_timesteps, model._n_updates = int(counters["num_timesteps"]), int(counters["n_updates"])
            model._episode_num = int(counters["episode_num"])
            model._current_progress_remaining = float(counters["progress_remaining"])
            if model.action_noise is not None:
                model.action_noise.noise_prev = _same_shape(arrays["noise_prev"], model.action_noise.noise_prev,
                                                            "noise_prev")
            venv = model.get_env()
            if state["env"] is not None:
                envstate.restore(venv.envs[0], state["env"],
                                 {key[4:]: value for key, value in arrays.items() if key.startswith("env:")})
                model._last_obs = arrays["last_obs"]
                model._last_episode_starts = arrays["last_episode_starts"]
                venv._reset_seeds()        # the env continues: the seed set at build time is not applied
            else:
                # the model's build seeded the env with the run's seed: draw episodes not seen yet instead
                venv.seed((seed + model.num_timesteps) % (schema.MAX_SEED + 1))
            name, keys, pos, has_gauss, cached = state["rng"]["numpy"]
            np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
            version, python_state, gauss = state["rng"]["python"]
            random.setstate((version, tuple(python_state), gauss))
            torch.set_rng_state(weights["torch_rng"])
        except (OSError, EOFError, ValueError, KeyError, TypeError, RuntimeError, IndexError,
                pickle.UnpicklingError, zipfile.BadZipFile) as exc:
            # json.JSONDecodeError is a ValueError
            raise InputError(f"{ckpt}: damaged checkpoint ({agents.error_summary(exc)}); "
                             f"delete it to restart the run") from None
        state["noise"] = None if model.action_noise is None else model.action_noise.noise_prev.copy()
        return model, state


def _same_shape(stored: np.ndarray, current: np.ndarray, name: str) -> np.ndarray:
    if stored.shape != current.shape:
        raise ValueError(f"{name} has shape {stored.shape}, the run needs {current.shape}")
    return stored
