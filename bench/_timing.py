"""Shared timing loop of the env benchmarks."""
from __future__ import annotations

import time

import gymnasium as gym
import numpy as np


def env_steps_per_s(env: gym.Env, steps: int, seed: int = 0) -> float:
    """Env steps/s of `env` under uniform random actions in [-0.3, 0.3], resetting at episode ends."""
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, size=(steps,) + env.action_space.shape)
    actions = actions.astype(np.float32)
    start = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[k])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)
