"""Seeded training of one agent: learning curve, checkpoints, resume (`train`).

With an output directory, `train` writes the run directory of hpo.runs (record, status, curve,
model, checkpoints); `resume=True` continues from its checkpoint exactly.

Everything random is seeded from `seed` (network init, env resets, exploration noise, replay
sampling), so the same seed on the same machine gives the same learning curve.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.errors import InputError
from envs.testcases import TestCase
from envs.wrappers import SecWrapper, penalty_scale
from hpo import agents
from hpo.evaluation import evaluate_model
from hpo.runs import RunDirectory, RunRecord, run_id
from hpo.schema import RunSpec, check_seed

CURVE_COLUMNS = ("episode", "step", "length", "partial", "reward", "reward_task", "reward_noise_free",
                 "penalty_p", "penalty_i", "kappa_p", "kappa_i", "actor_loss", "critic_loss", "learning_rate",
                 "wall_s")
EVAL_COLUMNS = ("step", "mean_reward", "mean_reward_noise_free", "rms_error", "wall_s")


class TrainingDiverged(FloatingPointError):
    """The run produced a non-finite loss, action or reward; continuing would be meaningless.

    `seeds`: the seeds of a batch that did (hpo.batched); empty for one run."""

    def __init__(self, message: str, seeds: Sequence[int] = ()):
        super().__init__(message)
        self.seeds = list(seeds)


@dataclass
class TrainResult:
    model: OffPolicyAlgorithm
    curve: pd.DataFrame
    out_dir: Path | None
    steps_per_s: float          # env steps per second of this process's training (0 if not trained here)


class DivergenceGuard(gym.Wrapper):
    """Outermost training wrapper: stops at the first non-finite action or reward."""

    def step(self, action):
        if not np.all(np.isfinite(action)):
            raise TrainingDiverged(f"non-finite action {action}")
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not math.isfinite(reward):
            raise TrainingDiverged(f"non-finite reward {reward}")
        return obs, reward, terminated, truncated, info


class LossGuard(BaseCallback):
    """Checks the losses SB3 logged in the last update (they are recorded before each rollout)."""

    def _on_rollout_start(self) -> None:
        for key, value in self.model.logger.name_to_value.items():
            if key.startswith("train/") and key.endswith("loss") and not math.isfinite(value):
                raise TrainingDiverged(f"{key} = {value} in the last update")

    def _on_step(self) -> bool:
        return True


class SecSchedule(BaseCallback):
    """Feeds the global training step k to the SEC penalty schedule kappa(k)."""

    def __init__(self, sec: SecWrapper):
        super().__init__()
        self.sec = sec

    def _on_training_start(self) -> None:
        self.sec.set_training_step(self.num_timesteps)

    def _on_step(self) -> bool:
        self.sec.set_training_step(self.num_timesteps)
        return True


class LearningCurve(BaseCallback):
    """One row per episode: per-step means of the training reward (with penalties and the
    1 - gamma factor), the task reward r_task (gamma 0, no penalties: the evaluation metric's
    scale), its noise-free version and the SEC penalty terms (0 for plain DDPG); at the row's
    step the penalty weights kappa_P(k), kappa_I(k), the last update's losses (NaN before the
    first), the actor's learning rate and the wall time. The episode still running when the
    curve is read is its last row, marked `partial`, so a budget shorter than one episode has
    a curve too.
    """

    _SUMMED = ("reward", "reward_task", "reward_noise_free", "penalty_p", "penalty_i")
    _LOSSES = {"actor_loss": "train/actor_loss", "critic_loss": "train/critic_loss"}

    def __init__(self, sec: SecWrapper | None, wall_s: Callable[[], float]):
        super().__init__()
        self.sec, self.wall_s = sec, wall_s
        self.rows: list[dict[str, Any]] = []
        self._sums = dict.fromkeys(self._SUMMED, 0.0)
        self._length = 0
        self._logged: dict[str, float] = {}

    def _on_training_start(self) -> None:
        # a resumed run's logger is new: the last update's losses come from the checkpoint
        self.model.logger.name_to_value.update(self._logged)

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        sums = self._sums
        sums["reward"] += float(self.locals["rewards"][0])
        sums["reward_task"] += info["reward_task"]
        sums["reward_noise_free"] += info.get("reward_noise_free", math.nan)
        sums["penalty_p"] += info.get("penalty_p", 0.0)
        sums["penalty_i"] += info.get("penalty_i", 0.0)
        self._length += 1
        if self.locals["dones"][0]:
            self.rows.append(self._row(partial=False))
            for key in ("reward", "reward_task", "kappa_p", "kappa_i"):     # for --tensorboard
                self.model.logger.record(f"curve/{key}", self.rows[-1][key])
            self._sums, self._length = dict.fromkeys(self._SUMMED, 0.0), 0
        return True

    def _row(self, partial: bool) -> dict[str, Any]:
        row = {"episode": len(self.rows) + 1, "step": self.num_timesteps, "length": self._length, "partial": partial}
        row.update({k: v / self._length for k, v in self._sums.items()})
        config = self.sec.config if self.sec is not None else None
        for name in ("p", "i"):
            row[f"kappa_{name}"] = 0.0 if config is None else penalty_scale(
                getattr(config, f"penalty_{name}"), getattr(config, f"penalty_{name}_decay_start"),
                config.total_steps, self.num_timesteps)
        logged = self.model.logger.name_to_value
        row.update({column: logged.get(key, math.nan) for column, key in self._LOSSES.items()})
        row["learning_rate"] = self.model.actor.optimizer.param_groups[0]["lr"]
        row["wall_s"] = round(self.wall_s(), 3)
        return row

    def frame(self) -> pd.DataFrame:
        rows = self.rows + [self._row(partial=True)] if self._length else self.rows
        return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))

    def state(self) -> dict[str, Any]:
        logged = {key: value for key, value in self.model.logger.name_to_value.items() if key.startswith("train/")}
        return {"rows": self.rows, "sums": self._sums, "length": self._length, "logged": logged}

    def restore(self, state: dict[str, Any], episode_in_progress: bool) -> None:
        self.rows, self._logged = state["rows"], state["logged"]
        if episode_in_progress:
            self._sums, self._length = state["sums"], state["length"]


class Every(BaseCallback):
    """Calls `action(step)` at the first rollout start at or after each multiple of `every`.

    Rollout starts are where the model is consistent (the last update done, every collected
    transition stored), so a checkpoint taken there resumes exactly.
    """

    def __init__(self, every: int, action: Callable[[int], None]):
        super().__init__()
        self.every, self.action = every, action
        self._next = every

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.every + 1) * self.every

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self._next:
            self._next = (self.num_timesteps // self.every + 1) * self.every
            self.action(self.num_timesteps)

    def _on_step(self) -> bool:
        return True


class ProgressBar(BaseCallback):
    def __init__(self, total: int, description: str):
        super().__init__()
        self.total, self.description = total, description
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, desc=self.description, unit="step",
                        dynamic_ncols=True, file=sys.stderr)

    def _on_step(self) -> bool:
        self.bar.update(1)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class _RestoreNoise(BaseCallback):
    """SB3 resets the action noise when learn() starts; a resumed run puts its state back."""

    def __init__(self, noise_prev: np.ndarray):
        super().__init__()
        self.noise_prev = noise_prev

    def _on_training_start(self) -> None:
        self.model.action_noise.noise_prev = self.noise_prev.copy()

    def _on_step(self) -> bool:
        return True


def find_sec_wrapper(env: gym.Env) -> SecWrapper | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, SecWrapper):
            return env
        env = env.env
    return None


# --- training ----------------------------------------------------------------------------------

def training_env(spec: RunSpec) -> gym.Env:
    """The run's training env under the divergence guard."""
    return DivergenceGuard(agents.make_training_env(spec.benchmark, spec.config, spec.method, spec.steps))


DEVICE_ENV = "SEC_HPO_DEVICE"


def worker_device() -> str:
    """The torch device that study and sweep workers train on: $SEC_HPO_DEVICE (cpu, cuda,
    cuda:N; default cpu), checked. `--device` of `sec-hpo study|sweep|paper` sets it for the
    workers a command starts (they inherit it); a cluster's workers set it in their environment,
    so CPU and GPU nodes can serve one study."""
    return check_device(os.environ.get(DEVICE_ENV) or "cpu")


def use_device(device: str | None) -> None:
    """`device` (checked) for the workers this process starts; None: $SEC_HPO_DEVICE or cpu,
    checked too. A bad device fails here, once, rather than in every trial."""
    if device is not None:
        os.environ[DEVICE_ENV] = check_device(device)
    worker_device()


def check_device(device: str) -> str:
    """`device` if this torch can train on it (cpu, cuda, cuda:N); InputError otherwise.

    SB3 falls back to the CPU for an unavailable CUDA, and the run record would then say cuda.
    """
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise InputError(f"device = {device!r} is not allowed; use cpu, cuda or cuda:N")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device = {device!r}: this torch has no usable CUDA device; use cpu")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise InputError(f"device = {device!r}: there are {torch.cuda.device_count()} CUDA devices")
    return device


def quiet_logger(tensorboard_dir: str | Path | None = None) -> Logger:
    """SB3's logger without SB3's default temporary folder (it leaves one per run in /tmp);
    with `tensorboard_dir`, SB3's TensorBoard output there."""
    if tensorboard_dir is None:
        return Logger(folder=None, output_formats=[])
    try:
        return configure(str(tensorboard_dir), ["tensorboard"])
    except OSError as exc:
        raise InputError(f"--tensorboard {tensorboard_dir}: cannot write there ({exc.strerror or exc})") from None


def train(spec: RunSpec, *, seed: int, out_dir: str | Path | None = None, progress: bool = True,
          eval_callback: Callable[[OffPolicyAlgorithm, int], None] | None = None, eval_every: int | None = None,
          eval_test_case: TestCase | None = None, resume: bool = False, checkpoint_every: int | None = None,
          torch_threads: int = 1, device: str = "cpu", tensorboard_dir: str | Path | None = None) -> TrainResult:
    """Train one agent as `spec` says (validated: hpo.schema.RunSpec) for `spec.steps` env steps.

    Every `eval_every` steps (between updates) `eval_callback(model, step)` runs, which may raise
    (e.g. optuna.TrialPruned, it propagates), and the deterministic policy is scored on
    `eval_test_case` (rows of EVAL_COLUMNS, in the run directory's eval.csv). The progress bar
    is drawn only on a terminal.
    With `out_dir`, the run directory of hpo.runs is written, under its lock;
    `checkpoint_every` defaults to steps // 20 (at least 10 000). `resume=True` continues the
    run in `out_dir` from its checkpoint (or returns it if finished, or starts it if it has
    none). Everything is checked before the first write. Raises TrainingDiverged on a
    non-finite loss, action or reward.
    """
    seed = check_seed(seed)
    device = check_device(device)
    periodic = eval_callback is not None or eval_test_case is not None
    if periodic and (isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 1):
        raise InputError(f"eval_every = {eval_every!r} must be an integer >= 1 with an evaluation")
    if checkpoint_every is not None and checkpoint_every < 1:
        raise InputError(f"checkpoint_every = {checkpoint_every} must be >= 1")
    if torch_threads < 1:
        raise InputError(f"torch_threads = {torch_threads} must be >= 1")
    if out_dir is None and resume:
        raise InputError("resume needs an out_dir")
    run = RunDirectory(out_dir) if out_dir is not None else None
    if run is not None:
        run.check_writable()
    if tensorboard_dir is not None and Path(tensorboard_dir).exists() and not Path(tensorboard_dir).is_dir():
        raise InputError(f"--tensorboard {tensorboard_dir}: exists and is not a directory")
    torch.set_num_threads(torch_threads)

    with run.lock() if run is not None else contextlib.nullcontext():
        restored = None
        if run is not None and run.exists():
            if not resume:
                raise InputError(f"{run.path} already holds a training run; pass --resume to continue it "
                                 f"or choose another --out")
            run.check_same_run(spec, seed)
            if run.finished():
                return TrainResult(agents.load_model(run.model_path, spec, seed=seed, device=device),
                                   run.read_curve(), run.path, 0.0)
            restored = run.load_checkpoint(spec, seed, device, fresh_env=lambda: training_env(spec))
        elif run is not None:
            run.create(RunRecord.new(spec, seed=seed, torch_threads=torch_threads, device=device))
        if restored is None:
            model = agents.build_model(spec.config, training_env(spec), algo=spec.algo, seed=seed,
                                       total_steps=spec.steps, device=device)
            state = None
        else:
            model, state = restored
        model.set_logger(quiet_logger(tensorboard_dir))

        start_step, start_time = model.num_timesteps, time.perf_counter()
        wall_before = 0.0 if state is None else state["wall_s"]

        def wall_s() -> float:
            return wall_before + time.perf_counter() - start_time

        sec = find_sec_wrapper(model.get_env().envs[0])
        curve = LearningCurve(sec, wall_s)
        evaluations: list[dict[str, float]] = []
        callbacks: list[BaseCallback] = [LossGuard(), curve]
        if sec is not None:
            callbacks.append(SecSchedule(sec))
        if state is not None:
            curve.restore(state["curve"], episode_in_progress=state["env"] is not None)
            evaluations = state["curve"].get("evaluations", [])
            if state["noise"] is not None:
                callbacks.append(_RestoreNoise(state["noise"]))

        def status(finished: bool) -> dict[str, Any]:
            elapsed = time.perf_counter() - start_time
            return {"steps_done": model.num_timesteps, "finished": finished, "episodes": len(curve.rows),
                    "wall_s": round(wall_s(), 3),
                    "steps_per_s": round((model.num_timesteps - start_step) / max(elapsed, 1e-9), 2)}

        def write_progress(frame: pd.DataFrame, finished: bool) -> None:
            if finished:
                run.finish(model, frame, status(True))
            else:
                run.write_progress(frame, status(False))
            if eval_test_case is not None:
                run.write_evaluations(pd.DataFrame(evaluations, columns=list(EVAL_COLUMNS)))

        if periodic:
            def evaluate(step: int) -> None:
                if eval_test_case is not None:
                    result = evaluate_model(model, spec, eval_test_case)
                    evaluations.append({"step": step, "mean_reward": result.mean_reward,
                                        "mean_reward_noise_free": result.mean_reward_noise_free,
                                        "rms_error": result.rms_error, "wall_s": round(wall_s(), 3)})
                    model.logger.record("eval/mean_reward", result.mean_reward)
                if eval_callback is not None:
                    eval_callback(model, step)

            callbacks.append(Every(eval_every, evaluate))
        if run is not None:
            # after the evaluation of the same step, which a resumed run does not repeat
            def checkpoint(step: int) -> None:
                run.save_checkpoint(model, {**curve.state(), "evaluations": evaluations}, round(wall_s(), 3))
                write_progress(curve.frame(), finished=False)

            callbacks.append(Every(checkpoint_every or max(10_000, spec.steps // 20), checkpoint))
        if progress and sys.stderr.isatty():     # carriage-return floods in logs otherwise
            callbacks.append(ProgressBar(spec.steps, run_id(spec, seed)))

        if model.num_timesteps < spec.steps:
            if spec.steps < spec.config["episode_steps"]:
                warnings.warn(f"steps = {spec.steps} is shorter than one episode (episode_steps = "
                              f"{spec.config['episode_steps']}); the curve will hold one unfinished episode")
            try:
                model.learn(total_timesteps=spec.steps - model.num_timesteps, callback=CallbackList(callbacks),
                            reset_num_timesteps=state is None)
            except TrainingDiverged as exc:
                raise TrainingDiverged(f"{run_id(spec, seed)}: {exc} "
                                       f"(after {model.num_timesteps} steps)") from None
        frame = curve.frame()
        if run is not None:
            write_progress(frame, finished=True)
        return TrainResult(model, frame, run.path if run else None, status(True)["steps_per_s"])
