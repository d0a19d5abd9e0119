"""Test cases: fixed, seeded episodes that score any controller (SPEC section 5).

A controller is a callable from the observation of the env it sees to an action, with an
optional `reset()` (called at every episode start) and an optional `wrap_env(env) -> env`
(an agent's feature/SEC stack), or a stable-baselines3 model trained on the bare plant env
(its deterministic `predict` is used). Every controller run on a test case sees the same seeds, so
the same loads, references and measurement noise.

Metrics are mean per-step task rewards with gamma = 0 and no SEC penalties, read from
`info["reward_task"]` (on measured signals) and `info["reward_noise_free"]` (true signals).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import pandas as pd

from envs.errors import InputError


@dataclass(frozen=True)
class BlockMetric:
    """Steady-state metric: mean over blocks j of mean(r[block j][skip:])."""

    block_steps: int
    skip_steps: int

    def __call__(self, rewards: np.ndarray) -> float:
        blocks = len(rewards) // self.block_steps
        return float(np.mean([rewards[j * self.block_steps + self.skip_steps:(j + 1) * self.block_steps].mean()
                              for j in range(blocks)]))


def mean_metric(rewards: np.ndarray) -> float:
    return float(np.mean(rewards))


@dataclass
class TestResult:
    test_case: str
    mean_reward: float                  # the paper's metric on measured signals
    mean_reward_noise_free: float       # the same metric on the true signals: the control error
    window_rewards: dict[str, float] = field(default_factory=dict)
    trace: pd.DataFrame | None = None

    def summary(self) -> dict[str, Any]:
        out = {"test_case": self.test_case, "mean_reward": self.mean_reward,
               "mean_reward_noise_free": self.mean_reward_noise_free}
        out.update({f"window_{name}": value for name, value in self.window_rewards.items()})
        return out


@dataclass
class TestCase:
    """Episodes of a plant env, one per seed, all scored with `metric`.

    `make_env()` builds the bare plant env (gamma 0, the test's load/references, fixed length).
    `windows` name step ranges [start, stop) of the first episode scored separately (load-step
    and reference-change windows for the qualitative figures).
    """

    name: str
    benchmark: str
    make_env: Callable[[], gym.Env]
    episode_seeds: Sequence[int]
    metric: Callable[[np.ndarray], float] = mean_metric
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
        rewards, noise_free, rows = [], [], []
        for episode, seed in enumerate(self.episode_seeds):
            obs, info = env.reset(seed=int(seed))
            if reset is not None:
                reset()
            episode_rewards, episode_noise_free = [], []
            done = False
            while not done:
                action = np.asarray(controller(obs), dtype=float)
                if not np.all(np.isfinite(action)):
                    raise FloatingPointError(f"{self.name}: controller returned a non-finite action {action}")
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                episode_rewards.append(info["reward_task"])
                episode_noise_free.append(info["reward_noise_free"])
                if trace:
                    rows.append(flatten_signals(info, episode=episode, step=len(episode_rewards), action=action))
            rewards.append(np.array(episode_rewards))
            noise_free.append(np.array(episode_noise_free))
        first = rewards[0]
        windows = {name: float(first[a:b].mean()) for name, (a, b) in self.windows.items()}
        return TestResult(
            test_case=self.name,
            mean_reward=float(np.mean([self.metric(r) for r in rewards])),
            mean_reward_noise_free=float(np.mean([self.metric(r) for r in noise_free])),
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


_REGISTRY: dict[str, dict[str, Callable[..., TestCase]]] = {}


def register(benchmark: str, name: str):
    """Decorator for a test-case factory `f(**options) -> TestCase`."""
    def decorate(factory):
        _REGISTRY.setdefault(benchmark, {})[name] = factory
        return factory
    return decorate


def _load_benchmark(benchmark: str) -> None:
    if benchmark == "grid":
        import envs.grid_cases  # noqa: F401  (registers)
    elif benchmark == "drive":
        import envs.drive_cases  # noqa: F401  (registers)
    else:
        raise InputError(f"unknown benchmark {benchmark!r}; choose one of grid, drive")


def test_case_names(benchmark: str) -> list[str]:
    _load_benchmark(benchmark)
    return sorted(_REGISTRY[benchmark])


def get_test_case(benchmark: str, name: str, **options: Any) -> TestCase:
    """The test case `name` of `benchmark`; options are the factory's (e.g. episodes=10)."""
    names = test_case_names(benchmark)
    if name not in names:
        raise InputError(f"unknown {benchmark} test case {name!r}; choose one of {', '.join(names)}")
    return _REGISTRY[benchmark][name](**options)
