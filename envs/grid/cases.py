"""The grid benchmark's test cases (docs/evaluation.md); seeds are fixed here once for everyone."""
from __future__ import annotations

import numpy as np
import pandas as pd

from envs.data import package_data
from envs.errors import InputError
from envs.grid.env import GridEnv
from envs.grid.load import LoadProcess, ProfileLoad, read_load_profile
from envs.testcases import MAX_EPISODES, MAX_STEPS, BlockMetric, TestCase, check_count

TRACKED_AXES = ("v_d", "v_q", "v_0")

STEADY_STATE_SEED = 20_001
LOAD_STEPS_SEED = 20_002
VALIDATION_SEED = 20_003   # seeds both the load profile and the measurement noise
HPO_SEED = 20_100          # episode j of the HPO objective set uses HPO_SEED + j
STEADY_STATE_BLOCK_STEPS, STEADY_STATE_SKIP_STEPS = 500, 100

# Our load-step windows on the 1 s profile: 50 steps before to 450 after the change (the
# paper's windows are unknown; docs/evaluation.md). Named by the change they contain.
LOAD_STEP_WINDOWS = {
    "step_200_to_14_ohm": (8002 - 50, 8002 + 450),
    "step_50_to_14_ohm": (6002 - 50, 6002 + 450),
    "step_100_to_50_ohm": (1001 - 50, 1001 + 450),
}


def profile_env(r_load_ohm: np.ndarray, episode_steps: int | None = None) -> GridEnv:
    """One episode over a load profile from the zero state, noise on, no resets; `episode_steps`
    (default: the profile's length) holds the last value beyond the profile's end."""
    return GridEnv(load=ProfileLoad(r_load_ohm), episode_steps=episode_steps or len(r_load_ohm),
                   random_initial_state=False)


def steady_state_loads() -> np.ndarray:
    return pd.read_csv(package_data("grid_steady_state_loads.csv"))["r_load_ohm"].to_numpy(dtype=float)


def steady_state() -> TestCase:
    loads = np.repeat(steady_state_loads(), STEADY_STATE_BLOCK_STEPS)
    return TestCase("steady-state", "grid", TRACKED_AXES, lambda: profile_env(loads), [STEADY_STATE_SEED],
                    metric=BlockMetric(STEADY_STATE_BLOCK_STEPS, STEADY_STATE_SKIP_STEPS),
                    description="20 DESSCA loads x 500 steps, one episode from zero, skip 100 per block")


def load_steps() -> TestCase:
    loads = read_load_profile(package_data("grid_load_steps_1s.csv"))
    return TestCase("load-steps", "grid", TRACKED_AXES, lambda: profile_env(loads), [LOAD_STEPS_SEED],
                    windows=LOAD_STEP_WINDOWS, description="1 s load-step profile, one episode from zero")


def validation(steps: int = 100_000) -> TestCase:
    steps = check_count("steps", steps, 1, MAX_STEPS)
    loads = LoadProcess().sample_profile(steps, seed=VALIDATION_SEED)
    return TestCase("validation", "grid", TRACKED_AXES, lambda: profile_env(loads), [VALIDATION_SEED],
                    description=f"{steps / 1e4:g} s of the random load process, no resets, from zero")


def hpo_objective(episodes: int = 100, episode_steps: int = 1000) -> TestCase:
    episodes = check_count("episodes", episodes, 1, MAX_EPISODES)
    episode_steps = check_count("episode_steps", episode_steps, 1, MAX_STEPS)
    return TestCase("hpo", "grid", TRACKED_AXES, lambda: GridEnv(episode_steps=episode_steps,
                                                                 random_initial_state=True),
                    [HPO_SEED + j for j in range(episodes)],
                    description=f"{episodes} episodes x {episode_steps} steps of the random load process, "
                                "random initial state")


def user_profile(path: str, episode_steps: int | None = None) -> TestCase:
    loads = read_load_profile(path)
    steps = len(loads) if episode_steps is None else check_count("episode_steps", episode_steps, 2, MAX_STEPS)
    if steps < 2:
        # found when a one-row profile scored the same for 0.01 Ohm and 1e300 Ohm
        raise InputError(f"load profile {path}: 1 row is a one-step episode, which scores the same for any load "
                         "and any controller (it starts from zero and the dead time holds the first action back "
                         "one step); give more rows, or episode_steps=N to hold the value for N steps")
    return TestCase("profile", "grid", TRACKED_AXES, lambda: profile_env(loads, steps), [LOAD_STEPS_SEED],
                    description=f"user load profile {path} ({len(loads)} rows, {steps} steps), one episode from zero")
