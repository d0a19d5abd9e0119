"""Seeded training of one agent with stable-baselines3: learning curve, checkpoints, resume (`train`).

With an output directory, `train` writes the run directory of hpo.agents.rundir (record, status,
curve, model) and checkpoints (hpo.agents.checkpoint); `resume=True` continues from its
checkpoint exactly.

Everything random is seeded from `seed` (network init, env resets, exploration noise, replay
sampling), so the same seed on the same machine gives the same learning curve.
"""
from __future__ import annotations

import contextlib
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import pandas as pd
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.errors import InputError
from envs.testcases import TestCase
from hpo.agents import build
from hpo.agents.callbacks import (
    DivergenceGuard,
    Every,
    ExactBudget,
    LearningCurve,
    LossGuard,
    ProgressBar,
    RestoreNoise,
    SecSchedule,
    TrainingDiverged,
    find_sec_wrapper,
)
from hpo.agents.checkpoint import Checkpoint
from hpo.agents.curve import EVAL_COLUMNS
from hpo.agents.device import check_device
from hpo.agents.evaluation import evaluate_model
from hpo.agents.rundir import RunDirectory, RunRecord, run_id
from hpo.agents.schema import RunSpec, check_seed, check_threads

EvalCallback = Callable[[OffPolicyAlgorithm, int], None]


@dataclass
class TrainResult:
    model: OffPolicyAlgorithm
    curve: pd.DataFrame
    out_dir: Path | None
    steps_per_s: float          # env steps per second of this process's training (0 if not trained here)


def training_env(spec: RunSpec) -> gym.Env:
    """The run's training env under the divergence guard."""
    return DivergenceGuard(build.make_training_env(spec.benchmark, spec.config, spec.method, spec.steps))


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
          eval_callback: EvalCallback | None = None, eval_every: int | None = None,
          eval_test_case: TestCase | None = None, resume: bool = False, checkpoint_every: int | None = None,
          torch_threads: int = 1, device: str = "cpu", tensorboard_dir: str | Path | None = None) -> TrainResult:
    """Train one agent as `spec` says (validated: hpo.agents.schema.RunSpec) for `spec.steps` env steps.

    Every `eval_every` steps (between updates) `eval_callback(model, step)` runs, which may raise
    (e.g. optuna.TrialPruned, it propagates), and the deterministic policy is scored on
    `eval_test_case` (rows of EVAL_COLUMNS, in the run directory's eval.csv). The progress bar
    is drawn only on a terminal.
    With `out_dir`, the run directory of hpo.agents.rundir is written, under its lock;
    `checkpoint_every` defaults to steps // 20 (at least 10 000). `resume=True` continues the
    run in `out_dir` from its checkpoint (or returns it if finished, or starts it if it has
    none). Everything is checked before the first write. Raises TrainingDiverged on a
    non-finite loss, action or reward.
    """
    seed, device = check_seed(seed), check_device(device)
    _check_options(eval_callback, eval_every, eval_test_case, checkpoint_every, torch_threads, out_dir, resume,
                   tensorboard_dir)
    build.check_replay_memory(spec)
    run = RunDirectory(out_dir) if out_dir is not None else None
    if run is not None:
        run.check_writable()
    torch.set_num_threads(torch_threads)
    with run.lock() if run is not None else contextlib.nullcontext():
        existing = run is not None and run.exists()
        if existing:
            if not resume:
                raise InputError(f"{run.path} already holds a training run; pass --resume to continue it "
                                 f"or choose another --out")
            run.check_same_run(spec, seed)
            if run.finished():
                return TrainResult(build.load_model(run.model_path, spec, seed=seed, device=device),
                                   run.read_curve(), run.path, 0.0)
        elif run is not None:
            run.create(RunRecord.new(spec, seed=seed, torch_threads=torch_threads, device=device))
        session = _Session(spec, seed, device, run, tensorboard_dir, restore=existing)
        callbacks = session.callbacks(progress=progress, eval_callback=eval_callback, eval_every=eval_every,
                                      eval_test_case=eval_test_case, checkpoint_every=checkpoint_every)
        return session.learn(callbacks)


def _check_options(eval_callback: EvalCallback | None, eval_every: int | None, eval_test_case: TestCase | None,
                   checkpoint_every: int | None, torch_threads: int, out_dir: str | Path | None, resume: bool,
                   tensorboard_dir: str | Path | None) -> None:
    periodic = eval_callback is not None or eval_test_case is not None
    if periodic and (isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 1):
        raise InputError(f"eval_every = {eval_every!r} must be an integer >= 1 with an evaluation")
    if checkpoint_every is not None and checkpoint_every < 1:
        raise InputError(f"checkpoint_every = {checkpoint_every} must be >= 1")
    check_threads(torch_threads, "torch_threads")
    if out_dir is None and resume:
        raise InputError("resume needs an out_dir")
    if tensorboard_dir is not None and Path(tensorboard_dir).exists() and not Path(tensorboard_dir).is_dir():
        raise InputError(f"--tensorboard {tensorboard_dir}: exists and is not a directory")


class _Session:
    """One call of `train` on a new or restored model: its curve, evaluations and clock, and what
    it writes into the run directory (if any)."""

    def __init__(self, spec: RunSpec, seed: int, device: str, run: RunDirectory | None,
                 tensorboard_dir: str | Path | None, restore: bool):
        self.spec, self.seed, self.run = spec, seed, run
        restored = None
        if restore:
            restored = Checkpoint(run.path).load(spec, seed, device, fresh_env=lambda: training_env(spec))
        if restored is None:
            self.model = build.build_model(spec.config, training_env(spec), algo=spec.algo, seed=seed,
                                           total_steps=spec.steps, device=device)
            self.state = None
        else:
            self.model, self.state = restored
        self.model.set_logger(quiet_logger(tensorboard_dir))
        self.start_step, self.start_time = self.model.num_timesteps, time.perf_counter()
        self.wall_before = 0.0 if self.state is None else self.state["wall_s"]
        self.sec = find_sec_wrapper(self.model.get_env().envs[0])
        self.curve = LearningCurve(self.sec, self.wall_s)
        self.evaluations: list[dict[str, float]] = []
        self.eval_test_case: TestCase | None = None

    def wall_s(self) -> float:
        return self.wall_before + time.perf_counter() - self.start_time

    def callbacks(self, *, progress: bool, eval_callback: EvalCallback | None, eval_every: int | None,
                  eval_test_case: TestCase | None, checkpoint_every: int | None) -> list[BaseCallback]:
        """The callbacks of this call, in the order SB3 runs them (the order is part of the run:
        an evaluation precedes the checkpoint of the same step, which a resumed run does not repeat)."""
        state, spec = self.state, self.spec
        callbacks: list[BaseCallback] = [ExactBudget(spec.steps, spec.config["train_freq"]), LossGuard(), self.curve]
        if self.sec is not None:
            callbacks.append(SecSchedule(self.sec))
        if state is not None:
            self.curve.restore(state["curve"], episode_in_progress=state["env"] is not None)
            self.evaluations = state["curve"].get("evaluations", [])
            if state["noise"] is not None:
                callbacks.append(RestoreNoise(state["noise"]))
        self.eval_test_case = eval_test_case
        if eval_callback is not None or eval_test_case is not None:
            callbacks.append(Every(eval_every, lambda step: self.evaluate(step, eval_callback)))
        if self.run is not None:
            callbacks.append(Every(checkpoint_every or max(10_000, spec.steps // 20), self.checkpoint))
        if progress and sys.stderr.isatty():     # carriage-return floods in logs otherwise
            callbacks.append(ProgressBar(spec.steps, run_id(spec, self.seed)))
        return callbacks

    def evaluate(self, step: int, eval_callback: EvalCallback | None) -> None:
        if self.eval_test_case is not None:
            result = evaluate_model(self.model, self.spec, self.eval_test_case)
            self.evaluations.append({"step": step, "mean_reward": result.mean_reward,
                                     "mean_reward_noise_free": result.mean_reward_noise_free,
                                     "rms_error": result.rms_error, "wall_s": round(self.wall_s(), 3)})
            self.model.logger.record("eval/mean_reward", result.mean_reward)
        if eval_callback is not None:
            eval_callback(self.model, step)

    def checkpoint(self, step: int) -> None:
        Checkpoint(self.run.path).save(self.model, {**self.curve.state(), "evaluations": self.evaluations},
                                       round(self.wall_s(), 3))
        self.write_progress(self.curve.frame(), finished=False)

    def status(self, finished: bool) -> dict[str, Any]:
        elapsed = time.perf_counter() - self.start_time
        return {"steps_done": self.model.num_timesteps, "finished": finished, "episodes": len(self.curve.rows),
                "wall_s": round(self.wall_s(), 3),
                "steps_per_s": round((self.model.num_timesteps - self.start_step) / max(elapsed, 1e-9), 2)}

    def write_progress(self, frame: pd.DataFrame, finished: bool) -> None:
        if finished:
            self.run.finish(self.model, frame, self.status(True))
        else:
            self.run.write_progress(frame, self.status(False))
        if self.eval_test_case is not None:
            self.run.write_evaluations(pd.DataFrame(self.evaluations, columns=list(EVAL_COLUMNS)))

    def learn(self, callbacks: list[BaseCallback]) -> TrainResult:
        """Train to the budget, then write the finished run; the result."""
        model, spec = self.model, self.spec
        if model.num_timesteps < spec.steps:
            if spec.steps < spec.config["episode_steps"]:
                warnings.warn(f"steps = {spec.steps} is shorter than one episode (episode_steps = "
                              f"{spec.config['episode_steps']}); the curve will hold one unfinished episode")
            try:
                model.learn(total_timesteps=spec.steps - model.num_timesteps, callback=CallbackList(callbacks),
                            reset_num_timesteps=self.state is None)
            except TrainingDiverged as exc:
                raise TrainingDiverged(f"{run_id(spec, self.seed)}: {exc} "
                                       f"(after {model.num_timesteps} steps)") from None
        frame = self.curve.frame()
        if self.run is not None:
            self.write_progress(frame, finished=True)
        return TrainResult(model, frame, self.run.path if self.run else None, self.status(True)["steps_per_s"])
