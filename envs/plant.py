"""The plant contract: what every benchmark's plant env offers the wrappers and the test cases.

A plant env is a gymnasium env with a 1-d Box action (normalised, the box is the actuator limit
unless the env says otherwise through `saturate`) and a 1-d observation that ENDS with the
tracked outputs y (`n_tracked` values, a class attribute) followed by their references y*
(`n_tracked` values), normalised alike. It says its sampling period `ts_s` [s], its episode
length `episode_steps` and whether its measurements carry noise (`has_measurement_noise`; without
noise, the noise-free metric is the task metric and reports leave it out). Per step, `info` carries:
  reward_task        the gamma = 0 task reward on the measured signals (the paper's metric);
  reward_noise_free  the same reward on the true signals (equal to reward_task without noise);
  tracking_error     the true error y* - y in physical units (V, A), one value per tracked axis.
Optional `saturate(u) -> u_applied`: the action the plant really applies to u (e.g. a per-phase
clip in another frame), so SEC's anti-windup sees the real limit. The plant knows nothing of RL.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.errors import InputError


def check_action(action: np.ndarray, space: gym.spaces.Box, who: str) -> np.ndarray:
    """`action` as a float array of the space's shape, all finite (else InputError)."""
    action = np.asarray(action, dtype=float)
    if action.shape != space.shape:
        raise InputError(f"{who} action must have shape {space.shape}, got {action.shape}")
    if not np.isfinite(action).all():
        raise InputError(f"{who} action must be finite, got {action}")
    return action


def clip_unit(x: np.ndarray) -> np.ndarray:
    """Saturate to [-1, 1] (two ufuncs: np.clip's Python layer costs more than the work here)."""
    return np.minimum(np.maximum(x, -1.0), 1.0)
