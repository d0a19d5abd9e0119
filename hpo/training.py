"""Seeded training of one agent: learning curve, checkpoints, resume (`train`).

With an output directory, `train` writes the run directory of hpo.runs (record, status, curve,
model, checkpoints); `resume=True` continues from its checkpoint exactly.

Everything random is seeded from `seed` (network init, env resets, exploration noise, replay
sampling), so the same seed on the same machine gives the same learning curve.
"""
from __future__ import annotations

import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.errors import InputError
from envs.wrappers import SecWrapper
from hpo import agents
from hpo.runs import RunDirectory, RunRecord, check_seed, run_id
from hpo.schema import RunSpec

CURVE_COLUMNS = ("episode", "step", "length", "reward", "reward_task", "reward_noise_free",
                 "penalty_p", "penalty_i")


class TrainingDiverged(FloatingPointError):
    """The run produced a non-finite loss, action or reward; continuing would be meaningless."""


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
    """One row per finished episode: per-step means of the training reward (with penalties and
    the 1 - gamma factor), the task reward r_task (gamma 0, no penalties: the evaluation
    metric's scale), its noise-free version, and the SEC penalty terms (0 for plain DDPG)."""

    _SUMMED = ("reward", "reward_task", "reward_noise_free", "penalty_p", "penalty_i")

    def __init__(self):
        super().__init__()
        self.rows: list[dict[str, float]] = []
        self._sums = dict.fromkeys(self._SUMMED, 0.0)
        self._length = 0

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
            row = {"episode": len(self.rows) + 1, "step": self.num_timesteps, "length": self._length}
            row.update({k: v / self._length for k, v in sums.items()})
            self.rows.append(row)
            self._sums, self._length = dict.fromkeys(self._SUMMED, 0.0), 0
        return True

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows, columns=list(CURVE_COLUMNS))

    def state(self) -> dict[str, Any]:
        return {"rows": self.rows, "sums": self._sums, "length": self._length}

    def restore(self, state: dict[str, Any], episode_in_progress: bool) -> None:
        self.rows = state["rows"]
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


def train(spec: RunSpec, *, seed: int, out_dir: str | Path | None = None, progress: bool = True,
          eval_callback: Callable[[OffPolicyAlgorithm, int], None] | None = None, eval_every: int | None = None,
          resume: bool = False, checkpoint_every: int | None = None, torch_threads: int = 1,
          device: str = "cpu") -> TrainResult:
    """Train one agent as `spec` says (validated: hpo.schema.RunSpec) for `spec.steps` env steps.

    `eval_callback(model, step)` runs every `eval_every` steps (between updates); it may raise
    (e.g. optuna.TrialPruned), which propagates. With `out_dir`, the run directory of hpo.runs
    is written; `checkpoint_every` defaults to steps // 20 (at least 10 000).
    `resume=True` continues the run in `out_dir` from its checkpoint (or returns it if finished,
    or starts it if it has none). Raises TrainingDiverged on a non-finite loss, action or reward.
    """
    seed = check_seed(seed)
    if eval_callback is not None and (eval_every is None or eval_every < 1):
        raise InputError(f"eval_every = {eval_every!r} must be an integer >= 1 when eval_callback is given")
    if out_dir is None and resume:
        raise InputError("resume needs an out_dir")
    torch.set_num_threads(torch_threads)

    run = RunDirectory(out_dir) if out_dir is not None else None
    restored = None
    if run is not None and run.exists():
        if not resume:
            raise InputError(f"{run.path} already holds a training run; pass --resume to continue it "
                             f"or choose another --out")
        run.check_same_run(spec, seed)
        if run.finished():
            return TrainResult(agents.load_model(run.model_path, spec.algo, device=device), run.read_curve(),
                               run.path, 0.0)
        restored = run.load_checkpoint(spec.algo, seed, device, fresh_env=lambda: training_env(spec))
    elif run is not None:
        run.create(RunRecord.new(spec, seed=seed, torch_threads=torch_threads, device=device))
    if restored is None:
        model = agents.build_model(spec.config, training_env(spec), algo=spec.algo, seed=seed,
                                   total_steps=spec.steps, device=device)
        state = None
    else:
        model, state = restored

    curve = LearningCurve()
    callbacks: list[BaseCallback] = [LossGuard(), curve]
    sec = find_sec_wrapper(model.get_env().envs[0])
    if sec is not None:
        callbacks.append(SecSchedule(sec))
    if state is not None:
        np.random.set_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        curve.restore(state["curve"], episode_in_progress=state["env"] is not None)
        if state["noise"] is not None:
            callbacks.append(_RestoreNoise(state["noise"]))
    start_step, start_time = model.num_timesteps, time.perf_counter()
    wall_before = 0.0 if state is None else state["wall_s"]

    def status(finished: bool) -> dict[str, Any]:
        elapsed = time.perf_counter() - start_time
        return {"steps_done": model.num_timesteps, "finished": finished, "episodes": len(curve.rows),
                "wall_s": round(wall_before + elapsed, 3),
                "steps_per_s": round((model.num_timesteps - start_step) / max(elapsed, 1e-9), 2)}

    if run is not None:
        def checkpoint(step: int) -> None:
            run.save_checkpoint(model, curve.state(), status(False)["wall_s"])
            run.write_progress(curve.frame(), status(False))

        callbacks.append(Every(checkpoint_every or max(10_000, spec.steps // 20), checkpoint))
    if eval_callback is not None:
        callbacks.append(Every(eval_every, lambda step: eval_callback(model, step)))
    if progress:
        callbacks.append(ProgressBar(spec.steps, run_id(spec, seed)))

    if model.num_timesteps < spec.steps:
        try:
            model.learn(total_timesteps=spec.steps - model.num_timesteps, callback=CallbackList(callbacks),
                        reset_num_timesteps=state is None)
        except TrainingDiverged as exc:
            raise TrainingDiverged(f"{run_id(spec, seed)}: {exc} "
                                   f"(after {model.num_timesteps} steps)") from None
    final = status(True)
    if run is not None:
        run.finish(model, curve.frame(), final)
    return TrainResult(model, curve.frame(), run.path if run else None, final["steps_per_s"])
