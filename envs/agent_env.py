"""Builds the agent-facing env stack for a benchmark: plant env -> (SEC) -> features."""
from __future__ import annotations

import gymnasium as gym

from envs.registry import get_benchmark
from envs.wrappers import SecConfig, SecWrapper, TrackingFeatures


def wrap_for_agent(env: gym.Env, *, past_measurements: int, sec: SecConfig | None) -> gym.Env:
    """Agent stack on top of a plant env: SEC (if `sec` is given) under the feature wrapper."""
    if sec is not None:
        env = SecWrapper(env, sec)
    return TrackingFeatures(env, past_measurements=past_measurements)


def make_agent_env(benchmark: str, *, episode_steps: int, past_measurements: int,
                   sec: SecConfig | None, reward_gamma: float, **plant_kwargs) -> gym.Env:
    """Training env for an agent (SEC-DDPG if `sec` is given, plain DDPG otherwise)."""
    env = get_benchmark(benchmark).make_plant_env(episode_steps=episode_steps, reward_gamma=reward_gamma,
                                                  **plant_kwargs)
    return wrap_for_agent(env, past_measurements=past_measurements, sec=sec)
