"""Builds the agent-facing env stack for a benchmark: plant env -> (SEC) -> features."""
from __future__ import annotations

import gymnasium as gym

from envs.errors import InputError
from envs.wrappers import SecConfig, SecWrapper, TrackingFeatures

BENCHMARKS = ("grid", "drive")


def make_plant_env(benchmark: str, *, episode_steps: int, reward_gamma: float = 0.0,
                   training: bool = True, **plant_kwargs) -> gym.Env:
    """The bare plant env. `training` = random initial state (grid) / random references (drive)."""
    if benchmark == "grid":
        from envs.grid import GridEnv
        return GridEnv(episode_steps=episode_steps, reward_gamma=reward_gamma,
                       random_initial_state=training, **plant_kwargs)
    if benchmark == "drive":
        from envs.drive import DriveEnv
        return DriveEnv(episode_steps=episode_steps, reward_gamma=reward_gamma,
                        random_references=training, **plant_kwargs)
    raise InputError(f"unknown benchmark {benchmark!r}; choose one of {', '.join(BENCHMARKS)}")


def wrap_for_agent(env: gym.Env, *, past_measurements: int, sec: SecConfig | None) -> gym.Env:
    """Agent stack on top of a plant env: SEC (if `sec` is given) under the feature wrapper."""
    if sec is not None:
        env = SecWrapper(env, sec)
    return TrackingFeatures(env, past_measurements=past_measurements)


def make_agent_env(benchmark: str, *, episode_steps: int, past_measurements: int,
                   sec: SecConfig | None, reward_gamma: float, **plant_kwargs) -> gym.Env:
    """Training env for an agent (SEC-DDPG if `sec` is given, plain DDPG otherwise)."""
    env = make_plant_env(benchmark, episode_steps=episode_steps, reward_gamma=reward_gamma, **plant_kwargs)
    return wrap_for_agent(env, past_measurements=past_measurements, sec=sec)
