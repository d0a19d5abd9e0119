"""What a training run directory holds (`RunRecord`, `RunDirectory`) and how runs are named.

A run directory holds
    config.json      the run record (`RunRecord`): benchmark, method, algo, seed, steps, resolved
                     config, package versions, git revision, torch threads, device, creation time
                     (written once, at the start)
    status.json      steps done, finished, wall time, env steps/s (rewritten at each checkpoint)
    curve.csv/.parquet  one row per training episode (hpo.agents.callbacks.LearningCurve)
    eval.csv         the periodic evaluations of `train --eval-every` (hpo.agents.curve.EVAL_COLUMNS)
    model.zip        the trained agent (SB3's format, written at the end; loaded by rebuilding
                     the network from config.json and reading only its weights)
    checkpoint/      every `checkpoint_every` steps, what `--resume` continues from exactly
                     (hpo.agents.checkpoint); deleted when the run finishes
    lock             who writes the directory (pid and host); locked while `train` runs

Nothing in a run directory is unpickled: a crafted file cannot run code when it is loaded.
Files are written to a temporary name and renamed, so a kill leaves the old file or the new one.

Training writes it; evaluation, sweeps and reports read it back (`read_run_record`).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

from envs.errors import InputError
from hpo.agents import schema
from hpo.common import files
from hpo.common.atomic import write_atomic
from hpo.common.provenance import git_revision, package_versions

if TYPE_CHECKING:
    import pandas as pd
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

# what a run leaves while it trains (hpo.agents.checkpoint); removed when it finishes
CHECKPOINT_DIRS = ("checkpoint", "checkpoint.old", "checkpoint.tmp")


def run_id(spec: schema.RunSpec, seed: int) -> str:
    """The one rule for run names, e.g. 'grid-sec-ddpg-ddpg-seed3' (benchmark-method-algo-seed)."""
    return f"{spec.benchmark}-{spec.method}-{spec.algo}-seed{seed}"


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
    if not path.exists():
        raise FileNotFoundError(2, "no such file (not a training run directory)", str(path))
    try:
        data = json.loads(files.read_bytes(path, files.JSON_MAX))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{path}: not valid JSON (a damaged run record)") from None
    return RunRecord.from_json(data, str(path))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(files.read_bytes(path, files.JSON_MAX))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{path}: not valid JSON (a damaged run directory)") from None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    with write_atomic(path, "--out") as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


# the replay buffer's arrays (SB3 ReplayBuffer), saved as npz instead of SB3's pickle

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
        if not path.exists():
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
        import pandas as pd
        path = files.check_regular(self.path / "curve.csv", files.TABLE_MAX)
        try:
            curve = pd.read_csv(path)
        except (ValueError, UnicodeDecodeError) as exc:     # pandas' ParserError is a ValueError
            raise InputError(f"{path}: not a learning curve ({' '.join(str(exc).split())[:120]})") from None
        missing = [c for c in ("step", "reward") if c not in curve.columns]
        numeric = not missing and all(pd.api.types.is_numeric_dtype(curve[c]) for c in ("step", "reward"))
        if missing or not numeric:
            raise InputError(f"{path}: not a learning curve (no numeric {' and '.join(missing) or 'step and reward'} "
                             "column)")
        return curve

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
        for name in CHECKPOINT_DIRS:
            shutil.rmtree(self.path / name, ignore_errors=True)

