"""The grid env and the agent wrappers batched over K environments.

The math is shared with the single-env classes (pure functions over trailing axes: the frame
changes and measurement of envs.grid.env, the SEC step, reward and features of envs.wrappers);
each class here holds the state of K envs as one array with a leading env axis, and
tests/test_batched.py checks that K single envs fed the same actions give the same numbers:

    VectorGridEnv            envs.grid.env.GridEnv (step and measurement; reset IS GridEnv.reset)
    VectorSecWrapper         envs.wrappers.SecWrapper
    VectorTrackingFeatures   envs.wrappers.TrackingFeatures

Arrays carry a leading env axis K. The API is gymnasium.vector's (`reset(seed=[...]) -> obs,
infos`, `step(actions) -> obs, rewards, terminations, truncations, infos`, infos a dict of
arrays) without autoreset: the episodes of one batch have the same length, so they all end at
the same step and the caller resets them together.

The drive's batched env is envs.drive.vector.VectorDriveEnv (the exact plant); the wrappers here
take either (each benchmark names its batched env: envs.benchmark.Benchmark.vector_env).
"""
from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np

from envs.errors import InputError
from envs.grid.env import GridEnv, measure, modulation_abc, rotate
from envs.grid.frames import park_matrices
from envs.grid.plant import GridPlant
from envs.plant import clip_unit
from envs.wrappers import SecConfig, sec_reward, sec_step, tracking_features


def check_actions(actions: np.ndarray, space: gym.spaces.Box, num_envs: int, who: str) -> np.ndarray:
    """The batched envs.plant.check_action: shape (K,) + space.shape, finite."""
    actions = np.asarray(actions, dtype=float)
    shape = (num_envs,) + space.shape
    if actions.shape != shape:
        raise InputError(f"{who} actions must have shape {shape}, got {actions.shape}")
    if not np.isfinite(actions).all():
        row = int(np.flatnonzero(~np.isfinite(actions).all(axis=1))[0])
        raise InputError(f"{who} action of env {row} must be finite, got {actions[row]}")
    return actions


class VectorGridEnv:
    """K `GridEnv`s of one configuration stepped as one batch over a batched `GridPlant`.

    Each env keeps what is its own: `GridEnv.reset` draws its initial state and its load and
    noise streams (so a batch reset with seed s is exactly a single env's reset with seed s),
    and its load source gives its R_load each step. (This class reads GridEnv's private
    noise stream and step angle: it is GridEnv's batched twin and moves with it.) The physics, the
    frames, the measurement
    and the reward are computed for all K at once, as in `GridEnv.step` and `GridEnv._measure`.
    """

    n_tracked = GridEnv.n_tracked

    def __init__(self, envs: Sequence[GridEnv]):
        envs = list(envs)
        if not envs:
            raise InputError("VectorGridEnv needs at least one GridEnv")
        first = envs[0]
        for env in envs:
            if not isinstance(env, GridEnv):
                raise InputError(f"VectorGridEnv batches GridEnv only, got {type(env).__name__}")
            if (env.params, env.episode_steps, env.reward_gamma, env.noise) != (
                    first.params, first.episode_steps, first.reward_gamma, first.noise):
                raise InputError("VectorGridEnv: all envs need the same params, episode_steps, reward_gamma and noise")
        self.envs = envs
        self.num_envs = len(envs)
        self.params, self.episode_steps = first.params, first.episode_steps
        self.reward_gamma, self.noise = first.reward_gamma, first.noise
        self.ts_s, self.has_measurement_noise = first.ts_s, first.has_measurement_noise
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.v_ref_dq0 = first.v_ref_dq0
        self._omega_ts = first._omega_ts
        self.plant = GridPlant(first.params, batch_shape=(self.num_envs,))
        self.steps = 0
        self._set_angle(0.0)

    @property
    def unwrapped(self) -> "VectorGridEnv":
        return self

    def _set_angle(self, theta_rad: float) -> None:
        # all envs are at the same step, so one angle (and one Park matrix) serves the batch
        self.theta_rad = theta_rad
        self._park, self._inverse_park = park_matrices(theta_rad)

    def reset(self, *, seed: Sequence[int | None] | None = None):
        seeds = [None] * self.num_envs if seed is None else list(seed)
        if len(seeds) != self.num_envs:
            raise InputError(f"VectorGridEnv.reset needs {self.num_envs} seeds, got {len(seeds)}")
        results = [env.reset(seed=None if s is None else int(s)) for env, s in zip(self.envs, seeds)]
        self.plant.reset(np.stack([env.plant.i_abc for env in self.envs]),
                         np.stack([env.plant.v_abc for env in self.envs]))
        self.steps = 0
        self._set_angle(0.0)
        self.pending_m_abc = np.zeros((self.num_envs, 3))
        if self.noise:
            # the rest of each env's noise stream for this episode, drawn at once: numpy's
            # Generator gives the same numbers as one draw of 3 per step
            self._noise_v = np.stack([env._noise_rng.normal(0.0, self.params.noise_std_v, (self.episode_steps, 3))
                                      for env in self.envs])
        obs = np.stack([obs for obs, _ in results])
        infos = {key: np.stack([np.asarray(info[key]) for _, info in results]) for key in results[0][1]}
        return obs, infos

    def saturate(self, u_dq0: np.ndarray) -> np.ndarray:
        """GridEnv.saturate for each row: per-phase clip in abc, seen back in dq0."""
        return rotate(self._park, modulation_abc(u_dq0, self._inverse_park))

    def step(self, actions: np.ndarray):
        if self.steps >= self.episode_steps:
            raise InputError("VectorGridEnv.step after the episodes ended; reset first")
        actions = check_actions(actions, self.single_action_space, self.num_envs, "VectorGridEnv")
        m_abc = modulation_abc(actions, self._inverse_park)
        applied, self.pending_m_abc = self.pending_m_abc, m_abc
        r_load = np.array([env.load.next_ohm() for env in self.envs])
        self.plant.step(applied, r_load[:, None])  # one balanced load per env, on all 3 phases
        self.steps += 1
        self._set_angle(self._omega_ts * self.steps)
        obs, info = self._measure()
        info["r_load_ohm"] = r_load
        info["m_abc"] = applied
        reward = info["reward_task"] * (1.0 - self.reward_gamma)
        truncated = np.full(self.num_envs, self.steps >= self.episode_steps)
        return obs, reward, np.zeros(self.num_envs, dtype=bool), truncated, info

    def _measure(self) -> tuple[np.ndarray, dict]:
        noise = self._noise_v[:, self.steps - 1] if self.noise else None
        return measure(self.plant.v_abc, self.plant.i_abc, noise, self._park, self.v_ref_dq0, self.params)


class VectorSecWrapper:
    """SecWrapper for K envs: zeta has one row per env; the training step k is the batch's."""

    def __init__(self, venv, config: SecConfig):
        inner = venv.single_action_space
        if not isinstance(inner, gym.spaces.Box) or len(inner.shape) != 1:
            raise InputError("VectorSecWrapper needs a 1-d Box action space")
        self.venv, self.config = venv, config
        self.num_envs, self.n_tracked = venv.num_envs, venv.n_tracked
        self.m = inner.shape[0]
        self._low, self._high = inner.low.astype(float), inner.high.astype(float)
        self.single_observation_space = venv.single_observation_space
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(2 * self.m,), dtype=np.float32)
        self._saturate = getattr(venv, "saturate", None)
        self.zeta = np.zeros((self.num_envs, self.m))
        self.training_step = 0

    @property
    def unwrapped(self) -> VectorGridEnv:
        return self.venv.unwrapped

    def set_training_step(self, step: int) -> None:
        self.training_step = int(step)

    def reset(self, **kwargs):
        self.zeta = np.zeros((self.num_envs, self.m))
        obs, info = self.venv.reset(**kwargs)
        info["action_memory"] = np.zeros((self.num_envs, 2 * self.m))
        return obs, info

    def step(self, actions: np.ndarray):
        actions = clip_unit(check_actions(actions, self.single_action_space, self.num_envs, "VectorSecWrapper"))
        u_p, u_i, u_applied, self.zeta = sec_step(self.zeta, actions, self.config, self._apply_limit)
        obs, reward, terminated, truncated, info = self.venv.step(u_applied)
        reward, penalty_p, penalty_i = sec_reward(reward, u_p, u_i, self.config, self.training_step)
        self.training_step += 1
        info.update(penalty_p=penalty_p, penalty_i=penalty_i, zeta=self.zeta.copy(),
                    u_applied=u_applied, action_memory=np.concatenate([u_p, self.zeta], axis=1))
        return obs, reward, terminated, truncated, info

    def _apply_limit(self, u: np.ndarray) -> np.ndarray:
        return self._saturate(u) if self._saturate is not None else np.clip(u, self._low, self._high)


class VectorTrackingFeatures:
    """TrackingFeatures for K envs: [plant obs, e = (y* - y)/2, action memory, past y], per row."""

    def __init__(self, venv, past_measurements: int = 5):
        if past_measurements < 0:
            raise InputError(f"past_measurements must be >= 0, got {past_measurements}")
        self.venv = venv
        self.num_envs = venv.num_envs
        self.xi = int(past_measurements)
        self.r = int(venv.n_tracked)
        self.n_memory = int(venv.single_action_space.shape[0])
        n_plant = venv.single_observation_space.shape[0]
        size = n_plant + self.r + self.n_memory + self.r * self.xi
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.single_action_space = venv.single_action_space
        self._clear()

    def _clear(self) -> None:
        self._memory = np.zeros((self.num_envs, self.n_memory))
        self._past = np.zeros((self.num_envs, self.r * self.xi))

    @property
    def unwrapped(self) -> VectorGridEnv:
        return self.venv.unwrapped

    def set_training_step(self, step: int) -> None:
        if hasattr(self.venv, "set_training_step"):
            self.venv.set_training_step(step)

    def reset(self, **kwargs):
        obs, info = self.venv.reset(**kwargs)
        self._clear()
        return self._features(obs), info

    def step(self, actions: np.ndarray):
        obs, reward, terminated, truncated, info = self.venv.step(actions)
        self._memory = info["action_memory"] if "action_memory" in info else clip_unit(np.asarray(actions, dtype=float))
        return self._features(obs), reward, terminated, truncated, info

    def _features(self, obs: np.ndarray) -> np.ndarray:
        features, self._past = tracking_features(obs, self._memory, self._past, self.r)
        return features


def wrap_for_agent(venv, *, past_measurements: int, sec: SecConfig | None):
    """The batched envs.agent_env.wrap_for_agent: SEC (if `sec` is given) under the features."""
    if sec is not None:
        venv = VectorSecWrapper(venv, sec)
    return VectorTrackingFeatures(venv, past_measurements=past_measurements)
