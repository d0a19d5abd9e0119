"""Test cases: fixed, seeded episodes that score any controller (SPEC section 5).

A controller is a callable from the observation of the env it sees to an action, with an
optional `reset()` (called at every episode start) and an optional `wrap_env(env) -> env`
(an agent's feature/SEC stack), or a stable-baselines3 model trained on the bare plant env
(its deterministic `predict` is used). Every controller run on a test case sees the same seeds, so
the same loads, references and measurement noise.

Metrics are mean per-step task rewards with gamma = 0 and no SEC penalties, read from
`info["reward_task"]` (on measured signals) and `info["reward_noise_free"]` (true signals), and
control metrics (RMS error, offset per axis) from the true `info["tracking_error"]` in physical
units, over the same scored steps. The test cases themselves live in the benchmark packages.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import pandas as pd



class ScoredBlocks:
    """A metric: the mean over scored blocks of the mean per-step reward in each block."""

    def blocks(self, steps: int) -> list[slice]:
        raise NotImplementedError

    def __call__(self, rewards: np.ndarray) -> float:
        return float(np.mean([rewards[block].mean() for block in self.blocks(len(rewards))]))


@dataclass(frozen=True)
class EpisodeMetric(ScoredBlocks):
    """Mean over the whole episode (one block, every step scored)."""

    def blocks(self, steps: int) -> list[slice]:
        return [slice(0, steps)]


@dataclass(frozen=True)
class BlockMetric(ScoredBlocks):
    """Steady-state metric: mean over blocks j of mean(r[block j][skip:])."""

    block_steps: int
    skip_steps: int

    def blocks(self, steps: int) -> list[slice]:
        return [slice(j * self.block_steps + self.skip_steps, (j + 1) * self.block_steps)
                for j in range(steps // self.block_steps)]


def control_metrics(errors: Sequence[np.ndarray], metric: ScoredBlocks,
                    axes: Sequence[str]) -> tuple[float, dict[str, float]]:
    """RMS of the true tracking error over the scored steps and all axes, and the offset per axis:
    the mean over blocks (of all episodes) of |mean error in the block|. `errors`: per episode
    (steps, axes) in physical units."""
    blocks = [episode[block] for episode in errors for block in metric.blocks(len(episode))]
    rms = float(np.sqrt(np.mean(np.concatenate(blocks) ** 2)))
    offsets = np.mean([np.abs(block.mean(axis=0)) for block in blocks], axis=0)
    return rms, dict(zip(axes, map(float, offsets)))


@dataclass
class TestResult:
    test_case: str
    mean_reward: float                  # the paper's metric on measured signals
    mean_reward_noise_free: float       # the same metric on the true signals: the control error
    rms_error: float                    # RMS true tracking error y* - y [V or A], scored steps, all axes
    offset: dict[str, float]            # per axis: mean over blocks of |mean true error| [V or A]
    steps: int = 0                      # env steps the test case ran (all episodes)
    window_rewards: dict[str, float] = field(default_factory=dict)
    trace: pd.DataFrame | None = None

    def summary(self) -> dict[str, Any]:
        out = {"test_case": self.test_case, "mean_reward": self.mean_reward,
               "mean_reward_noise_free": self.mean_reward_noise_free, "rms_error": self.rms_error}
        out.update({f"offset_{axis}": value for axis, value in self.offset.items()})
        out.update({f"window_{name}": value for name, value in self.window_rewards.items()})
        return out


@dataclass
class TestCase:
    """Episodes of a plant env, one per seed, all scored with `metric`.

    `make_env()` builds the bare plant env (gamma 0, the test's load/references, fixed length).
    `tracked_axes` names the axes of the env's `info["tracking_error"]` (the benchmark's tracked
    signals). `windows` name step ranges [start, stop) of the first episode scored separately
    (load-step and reference-change windows for the qualitative figures).
    """

    name: str
    benchmark: str
    tracked_axes: tuple[str, ...]
    make_env: Callable[[], gym.Env]
    episode_seeds: Sequence[int]
    metric: ScoredBlocks = EpisodeMetric()
    windows: dict[str, tuple[int, int]] = field(default_factory=dict)
    description: str = ""

    def run(self, controller: Callable, trace: bool = False) -> TestResult:
        if hasattr(controller, "predict") and not callable(controller):
            model = controller
            controller = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
        env = self.make_env()
        wrap = getattr(controller, "wrap_env", None)
        if wrap is not None:
            env = wrap(env)
        reset = getattr(controller, "reset", None)
        rewards, noise_free, errors, rows = [], [], [], []
        for episode, seed in enumerate(self.episode_seeds):
            obs, info = env.reset(seed=int(seed))
            if reset is not None:
                reset()
            episode_rewards, episode_noise_free, episode_errors = [], [], []
            done = False
            while not done:
                action = np.asarray(controller(obs), dtype=float)
                if not np.all(np.isfinite(action)):
                    raise FloatingPointError(f"{self.name}: controller returned a non-finite action {action}")
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                episode_rewards.append(info["reward_task"])
                episode_noise_free.append(info["reward_noise_free"])
                episode_errors.append(info["tracking_error"])
                if trace:
                    rows.append(flatten_signals(info, episode=episode, step=len(episode_rewards), action=action))
            rewards.append(np.array(episode_rewards))
            noise_free.append(np.array(episode_noise_free))
            errors.append(np.array(episode_errors))
        first = rewards[0]
        windows = {name: float(first[a:b].mean()) for name, (a, b) in self.windows.items()}
        rms_error, offset = control_metrics(errors, self.metric, self.tracked_axes)
        return TestResult(
            test_case=self.name,
            mean_reward=float(np.mean([self.metric(r) for r in rewards])),
            mean_reward_noise_free=float(np.mean([self.metric(r) for r in noise_free])),
            rms_error=rms_error,
            offset=offset,
            steps=sum(len(r) for r in rewards),
            window_rewards=windows,
            trace=pd.DataFrame(rows) if trace else None,
        )


_FRAME_LABELS = {"_dq0": "dq0", "_abc": "abc", "_dq": "dq"}


def flatten_signals(info: dict, **extra: Any) -> dict[str, float]:
    """One trace row: scalars as they are, vectors as one column per component.

    A vector named *_dq0, *_abc or *_dq gets the component letters (v_dq0 -> v_d, v_q, v_0);
    others get an index (action -> action_0, action_1, ...).
    """
    row: dict[str, float] = {}
    for key, value in {**extra, **info}.items():
        array = np.asarray(value, dtype=float)
        if array.ndim == 0:
            row[key] = float(array)
            continue
        labels = [str(j) for j in range(array.size)]
        stem = key
        for suffix, letters in _FRAME_LABELS.items():
            if key.endswith(suffix) and array.size == len(letters):
                stem, labels = key[: -len(suffix)], list(letters)
                break
        for label, component in zip(labels, array.ravel()):
            row[f"{stem}_{label}"] = float(component)
    return row

