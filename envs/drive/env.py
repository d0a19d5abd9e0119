"""Drive benchmark env: PMSM current control in the rotor-fixed dq frame, normalised, on either
plant: the exact vectorised plant (`envs.drive.plant`) or gym-electric-motor (`envs.drive.gem_env`).

It follows the plant contract (envs.plant) identically on both.
"""
from __future__ import annotations

from typing import Literal, get_args

import gymnasium as gym
import numpy as np

from envs.drive.plant import (
    DriveParams,
    DrivePlant,
    DriveStep,
    check_references,
    current_tracking_reward,
    draw_training_reference,
    gem_reference_rng,
)
from envs.errors import InputError
from envs.plant import check_action, clip_unit

__all__ = ["DEFAULT_PLANT", "PLANTS", "DriveEnv", "DriveParams", "check_plant", "check_references",
           "current_tracking_reward"]

Plant = Literal["vector", "gem"]
PLANTS: tuple[str, ...] = get_args(Plant)
# The default everywhere (training and the test cases): the vector plant is the exact solution of
# the model GEM integrates (GEM's adaptive solver is off by up to 2e-9 A on the PI's test episode,
# 7e-8 A under random actions; the PI's test-case metrics agree to ~1e-9), its state is plain
# data, so a training run resumes exactly, and it steps 5-7x faster alone and >100x batched.
# GEM stays the reference: plant="gem" runs the same env on GEM itself.
DEFAULT_PLANT: Plant = "vector"


def check_plant(plant: str) -> str:
    """`plant` if it names a drive plant: vector (the exact plant) or gem (the reference simulator)."""
    if plant not in PLANTS:
        raise InputError(f"plant = {plant!r} must be one of {', '.join(PLANTS)}")
    return plant


class DriveEnv(gym.Env):
    """PMSM current control in the rotor-fixed dq frame, normalised.

    Observation (`observation_dtype`, float32 by default): [i_dq / i_lim (2), i*_dq / i_lim (2)];
    i* is the reference the next step is scored against. Action: dq voltage in [-1, 1]^2
    (1 = u_supply / 2), clipped to the box, applied one step later (dead time; zeros first;
    the converter further clips each phase to +-u_supply / 2). Reward: `current_tracking_reward` with
    discount `reward_gamma`; no measurement noise, so `info["reward_noise_free"]` equals
    `info["reward_task"]`. `info`: i_dq and i_ref_dq (the reference this step is scored against)
    [A], u_dq (the applied, dead-time delayed voltage) [V], `tracking_error` i*_dq - i_dq [A].
    Nothing happens at the current limit i_lim (no clip, no termination; it is the normalisation
    only). Episodes end by truncation after `episode_steps`.

    References: `random_references=True` draws one per episode at reset (training); otherwise
    `references` ((n, 2), normalised) are played in one episode, each for `block_steps` steps.
    `reset(seed=s)` reproduces the episode; one seed at the first reset makes a whole run
    reproducible, since later resets draw the episode's seed from this env's generator.

    `plant`: "vector" (the default, `DrivePlant`) or "gem" (gym-electric-motor, with its ODE
    `solver`, `envs.drive.gem_env.SOLVERS`, default dopri5); a seed gives the same references on both.
    """

    metadata = {"render_modes": []}
    n_tracked = 2
    has_measurement_noise = False

    def __init__(self, episode_steps: int = 1000, reward_gamma: float = 0.0, random_references: bool = True,
                 references: np.ndarray | None = None, block_steps: int = 500, solver: str | None = None,
                 observation_dtype: type[np.floating] = np.float32, params: DriveParams = DriveParams(),
                 plant: Plant = DEFAULT_PLANT):
        if episode_steps < 1:
            raise InputError(f"episode_steps must be >= 1, got {episode_steps}")
        if random_references == (references is not None):
            raise InputError("DriveEnv needs either random_references=True or a reference schedule "
                             "(references=(n, 2) array), not both or neither")
        plant = check_plant(plant)
        if solver is not None and plant != "gem":
            raise InputError(f"solver={solver!r} is gym-electric-motor's ODE solver: pass it with plant='gem' "
                             "(the vector plant solves the step exactly)")
        self.params = params
        self.ts_s = params.ts_s
        self.episode_steps = int(episode_steps)
        self.reward_gamma = reward_gamma
        self.schedule = None if references is None else check_references(references)
        self.block_steps = int(block_steps)
        self.plant_name = plant
        if plant == "gem":
            from envs.drive.gem_env import GemDrive  # imports GEM (and matplotlib) only when asked for

            self.simulation = GemDrive(self.schedule, block_steps, solver or "dopri5", params)
        else:
            self.simulation = DrivePlant(params, block_steps)
        self.observation_dtype = observation_dtype
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=observation_dtype)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.steps = 0
        # GEM reseeds itself from OS entropy on every unseeded reset; a seed from our stream keeps runs reproducible
        episode_seed = int(self.np_random.integers(0, 2**63))
        if self.plant_name == "gem":
            i_dq, reference = self.simulation.reset(episode_seed)
        else:
            table = draw_training_reference(gem_reference_rng(episode_seed)) if self.schedule is None else self.schedule
            i_dq, reference = self.simulation.reset(table)
        obs = np.concatenate([i_dq, reference]).astype(self.observation_dtype)
        return obs, {"i_dq": i_dq * self.params.i_lim, "i_ref_dq": reference * self.params.i_lim}

    def step(self, action: np.ndarray):
        out = self.simulation.step(clip_unit(check_action(action, self.action_space, "DriveEnv")))
        self.steps += 1
        obs, info = step_signals(out, self.params.i_lim, self.observation_dtype)
        reward_task = float(out.reward_task)
        # no measurement noise on the drive: reward_noise_free repeats reward_task (the plant contract)
        info.update(reward_task=reward_task, reward_noise_free=reward_task)
        return obs, reward_task * (1.0 - self.reward_gamma), False, self.steps >= self.episode_steps, info


def step_signals(out: DriveStep, i_lim: float, dtype: type[np.floating]) -> tuple[np.ndarray, dict]:
    """A step's observation [i_dq, next i*_dq] / i_lim and its physical signals [A, V] (info, without
    the rewards), over trailing axes."""
    obs = np.concatenate([out.i_dq, out.next_i_ref_dq], axis=-1).astype(dtype)
    i_dq, i_ref_dq = out.i_dq * i_lim, out.i_ref_dq * i_lim
    return obs, {"i_dq": i_dq, "i_ref_dq": i_ref_dq, "u_dq": out.u_dq_v, "tracking_error": i_ref_dq - i_dq}
