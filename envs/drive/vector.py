"""The drive env batched over K environments: `VectorDriveEnv`.

K `DriveEnv`s on the vector plant, stepped as one `DrivePlant` of batch shape (K,) through the
same pure functions the single env uses, so the batch equals its envs run one by one, bit for bit.
The API is envs.vector's (gymnasium.vector's without autoreset): arrays with a leading env axis,
`reset(seed=[...]) -> obs, infos`, `step(actions) -> obs, rewards, terminations, truncations,
infos`; the episodes of one batch have the same length and are reset together.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from envs.drive.env import DriveEnv, step_signals
from envs.drive.plant import DrivePlant
from envs.errors import InputError
from envs.plant import clip_unit
from envs.vector import check_actions


def _configuration(env: DriveEnv) -> tuple:
    schedule = None if env.schedule is None else env.schedule.tobytes()
    return (env.params, env.episode_steps, env.reward_gamma, env.observation_dtype, env.block_steps, schedule)


class VectorDriveEnv:
    """K `DriveEnv(plant="vector")`s of one configuration as one batch.

    Each env keeps what is its own: `DriveEnv.reset` draws its episode seed and references from its
    own generator (so a batch reset with seed s is a single env's reset with seed s). The plant,
    the references' bookkeeping, the reward and the observation are computed for all K at once.
    """

    n_tracked = DriveEnv.n_tracked
    has_measurement_noise = False

    def __init__(self, envs: Sequence[DriveEnv]):
        envs = list(envs)
        if not envs:
            raise InputError("VectorDriveEnv needs at least one DriveEnv")
        for env in envs:
            if not isinstance(env, DriveEnv) or env.plant_name != "vector":
                raise InputError("VectorDriveEnv batches DriveEnv(plant='vector') only")
            if _configuration(env) != _configuration(envs[0]):
                raise InputError("VectorDriveEnv: all envs need the same params, episode_steps, reward_gamma, "
                                 "observation_dtype, block_steps and references")
        first = envs[0]
        self.envs = envs
        self.num_envs = len(envs)
        self.params, self.episode_steps, self.reward_gamma = first.params, first.episode_steps, first.reward_gamma
        self.ts_s, self.observation_dtype = first.ts_s, first.observation_dtype
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.plant = DrivePlant(first.params, first.block_steps, batch_shape=(self.num_envs,))
        self.steps = 0

    @property
    def unwrapped(self) -> "VectorDriveEnv":
        return self

    def reset(self, *, seed: Sequence[int | None] | None = None):
        seeds = [None] * self.num_envs if seed is None else list(seed)
        if len(seeds) != self.num_envs:
            raise InputError(f"VectorDriveEnv.reset needs {self.num_envs} seeds, got {len(seeds)}")
        results = [env.reset(seed=None if s is None else int(s)) for env, s in zip(self.envs, seeds)]
        # reference tables (n, 2) per env -> (n, K, 2): the batch axis before the components
        self.plant.reset(np.stack([env.simulation.references for env in self.envs], axis=-2))
        self.steps = 0
        obs = np.stack([obs for obs, _ in results])
        infos = {key: np.stack([info[key] for _, info in results]) for key in results[0][1]}
        return obs, infos

    def step(self, actions: np.ndarray):
        if self.steps >= self.episode_steps:
            raise InputError("VectorDriveEnv.step after the episodes ended; reset first")
        out = self.plant.step(clip_unit(check_actions(actions, self.single_action_space, self.num_envs,
                                                      "VectorDriveEnv")))
        self.steps += 1
        obs, info = step_signals(out, self.params.i_lim, self.observation_dtype)
        info.update(reward_task=out.reward_task, reward_noise_free=out.reward_task)
        truncated = np.full(self.num_envs, self.steps >= self.episode_steps)
        return obs, out.reward_task * (1.0 - self.reward_gamma), np.zeros(self.num_envs, dtype=bool), truncated, info
