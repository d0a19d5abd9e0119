"""The pieces an SB3 training run is assembled from (hpo.agents.training.train): the divergence
guards, the SEC penalty schedule, the learning curve, periodic actions (evaluations, checkpoints)
and the progress bar. Each is a gymnasium wrapper or an SB3 callback with one job."""
from __future__ import annotations

import math
import sys
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from envs.wrappers import SecWrapper
from hpo.agents.curve import CURVE_COLUMNS, SUMMED, curve_row


class TrainingDiverged(FloatingPointError):
    """The run produced a non-finite loss, action or reward; continuing would be meaningless.

    `seeds`: the seeds of a batch that did (hpo.agents.batched); empty for one run."""

    def __init__(self, message: str, seeds: Sequence[int] = ()):
        super().__init__(message)
        self.seeds = list(seeds)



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


class ExactBudget(BaseCallback):
    """Ends training at the budget: each collection is min(train_freq, steps left) env steps.

    SB3 collects whole train_freq chunks, so a train_freq that does not divide the budget trains
    past it (a train_freq of 10 609 on a 15 000-step budget collects 21 218 steps and takes as many
    gradient steps); here the last chunk is cut at the budget and its steps are trained on (as
    many gradient steps as collected, gradient_steps = -1). Every other chunk is SB3's."""

    def __init__(self, total_steps: int, train_freq: int):
        super().__init__()
        self.total_steps, self.train_freq = total_steps, train_freq

    def _chunk(self) -> None:
        left = self.total_steps - self.model.num_timesteps
        if left > 0:   # read by learn() when it starts the next collection
            self.model.train_freq = TrainFreq(min(self.train_freq, left), TrainFrequencyUnit.STEP)

    def _on_training_start(self) -> None:
        self._chunk()

    def _on_rollout_end(self) -> None:
        self._chunk()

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

    _LOSSES = {"actor_loss": "train/actor_loss", "critic_loss": "train/critic_loss"}

    def __init__(self, sec: SecWrapper | None, wall_s: Callable[[], float]):
        super().__init__()
        self.sec, self.wall_s = sec, wall_s
        self.rows: list[dict[str, Any]] = []
        self._sums = dict.fromkeys(SUMMED, 0.0)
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
            self._sums, self._length = dict.fromkeys(SUMMED, 0.0), 0
        return True

    def _row(self, partial: bool) -> dict[str, Any]:
        logged = self.model.logger.name_to_value
        return curve_row(episode=len(self.rows) + 1, step=self.num_timesteps, length=self._length, partial=partial,
                         sums=self._sums, sec=self.sec.config if self.sec is not None else None,
                         losses={column: logged.get(key, math.nan) for column, key in self._LOSSES.items()},
                         learning_rate=self.model.actor.optimizer.param_groups[0]["lr"], wall_s=self.wall_s())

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


class RestoreNoise(BaseCallback):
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
