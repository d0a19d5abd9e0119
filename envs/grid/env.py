"""Grid benchmark env: the plant in the dq0 frame with dead time, measurement noise, load source,
normalisation and the task reward (docs/benchmarks.md, grid). It follows the plant contract (envs.plant).

The frame changes, the measurement and the reward are pure functions over trailing axes
(`rotate`, `modulation_abc`, `measure`, `voltage_tracking_reward`), shared with the batched env of
envs.vector: `GridEnv` and `VectorGridEnv` only hold the state (plant, angle, pending action,
random streams).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from envs.errors import InputError
from envs.grid.frames import park_matrices
from envs.grid.load import LoadProcess, LoadSource
from envs.grid.plant import GridParams, GridPlant
from envs.plant import check_action, clip_unit


def voltage_tracking_reward(v_ref_dq0: np.ndarray, v_dq0: np.ndarray, v_lim: float, gamma: float) -> np.ndarray:
    """Mean root error r_v = -(1 - gamma)/3 sum_{d,q,0} sqrt(|v* - v| / v_lim), over the last axis."""
    return -(1.0 - gamma) / 3.0 * np.sqrt(np.abs(v_ref_dq0 - v_dq0) / v_lim).sum(axis=-1)


def rotate(matrix: np.ndarray, x: np.ndarray) -> np.ndarray:
    """matrix @ x over the last axis of x (a frame change of one vector or of a batch of them).

    Written out elementwise, not as matmul: BLAS and numpy's matmul loops round a vector and a
    batch differently, and a batch must compute exactly what its envs compute alone."""
    return matrix[..., 0] * x[..., 0, None] + matrix[..., 1] * x[..., 1, None] + matrix[..., 2] * x[..., 2, None]


def modulation_abc(action_dq0: np.ndarray, inverse_park: np.ndarray) -> np.ndarray:
    """The abc modulation of a dq0 action: back-transformed with the step's angle, clipped per phase."""
    return clip_unit(rotate(inverse_park, action_dq0))


def measure(v_abc: np.ndarray, i_abc: np.ndarray, noise_v: np.ndarray | None, park: np.ndarray,
            v_ref_dq0: np.ndarray, p: GridParams) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The observation and the physical signals at the step's angle (Park matrix `park`).

    The measurement adds `noise_v` [V] to the abc voltages (None: no noise); the observation
    (float32) is [i_dq0/i_lim, measured v_dq0/v_lim, v*_dq0/v_lim]; the rewards are the gamma = 0
    task reward on the measured and on the true voltage (the evaluation metric).
    """
    v_abc_measured = v_abc if noise_v is None else v_abc + noise_v
    # rows: measured v, true v, true i; one frame change for the three (elementwise: see rotate)
    signals_dq0 = rotate(park, np.stack([v_abc_measured, v_abc, i_abc], axis=-2))
    v_dq0_measured, v_dq0, i_dq0 = signals_dq0[..., 0, :], signals_dq0[..., 1, :], signals_dq0[..., 2, :]
    v_ref = np.broadcast_to(v_ref_dq0, v_dq0.shape)
    obs = np.concatenate([i_dq0 / p.i_lim, v_dq0_measured / p.v_lim, v_ref / p.v_lim], axis=-1).astype(np.float32)
    rewards = voltage_tracking_reward(v_ref_dq0, signals_dq0[..., :2, :], p.v_lim, 0.0)
    return obs, {"i_dq0": i_dq0, "v_dq0": v_dq0, "v_measured_dq0": v_dq0_measured, "v_ref_dq0": v_ref,
                 "reward_task": rewards[..., 0], "reward_noise_free": rewards[..., 1],
                 "tracking_error": v_ref_dq0 - v_dq0}


class GridEnv(gym.Env):
    """Voltage control of the inverter-fed LC filter in the rotating dq0 frame.

    Observation (float32, normalised): [i_dq0/i_lim (3), v_dq0/v_lim (3), v*_dq0/v_lim (3)];
    the voltages are the noisy measurements. The last `n_tracked` pairs (v, v*) are what the
    feature wrapper builds errors from.
    Action: dq0 modulation, transformed to abc with the observation's angle, clipped per phase
    to [-1, 1] (the only limit, as in the authors' plant: a dq0 action outside the unit box is
    valid when its abc image is inside), applied one step later (dead time; zeros first).
    Reward: `voltage_tracking_reward` on the measured voltage with discount `reward_gamma`.
    `info["tracking_error"]` is the true v*_dq0 - v_dq0 [V]. Episodes end by truncation after
    `episode_steps`.
    """

    metadata = {"render_modes": []}
    n_tracked = 3

    def __init__(self, load: LoadSource | None = None, episode_steps: int = 1000,
                 random_initial_state: bool = True, reward_gamma: float = 0.0,
                 noise: bool = True, params: GridParams = GridParams()):
        if episode_steps < 1:
            raise InputError(f"episode_steps must be >= 1, got {episode_steps}")
        self.params = params
        self.load = load if load is not None else LoadProcess()
        self.episode_steps = int(episode_steps)
        self.random_initial_state = random_initial_state
        self.reward_gamma = reward_gamma
        self.noise = noise
        self.ts_s = params.ts_s
        self.plant = GridPlant(params)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(9,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self._omega_ts = 2.0 * math.pi * params.f_hz * params.ts_s
        self.v_ref_dq0 = np.array([params.v_nom, 0.0, 0.0])
        self._reset_state()

    @property
    def has_measurement_noise(self) -> bool:
        return self.noise

    def _reset_state(self) -> None:
        self.steps = 0
        self._set_angle(0.0)
        self.pending_m_abc = np.zeros(3)

    def _set_angle(self, theta_rad: float) -> None:
        # one angle per step for the observation and for the action computed from it
        self.theta_rad = theta_rad
        self._park, self._inverse_park = park_matrices(theta_rad)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._reset_state()
        p = self.params
        if self.random_initial_state:
            i0 = self.np_random.uniform(-p.i_nom, p.i_nom, 3)
            v0 = self.np_random.uniform(-p.v_nom, p.v_nom, 3)
        else:
            i0 = v0 = np.zeros(3)
        # independent streams, so the load and the noise do not depend on the controller
        load_seed, noise_seed = self.np_random.integers(0, 2**63, size=2)
        self._noise_rng = np.random.default_rng(noise_seed)
        self.load.reset(np.random.default_rng(load_seed))
        self.plant.reset(i0, v0)
        obs, signals = self._measure()
        return obs, signals

    def saturate(self, u_dq0: np.ndarray) -> np.ndarray:
        """The dq0 action the plant really applies: per-phase clip in abc, seen back in dq0."""
        return rotate(self._park, modulation_abc(u_dq0, self._inverse_park))

    def step(self, action: np.ndarray):
        action = check_action(action, self.action_space, "GridEnv")
        m_abc = modulation_abc(action, self._inverse_park)
        applied, self.pending_m_abc = self.pending_m_abc, m_abc
        r_load = self.load.next_ohm()
        self.plant.step(applied, r_load)
        self.steps += 1
        self._set_angle(self._omega_ts * self.steps)
        obs, info = self._measure()
        info["r_load_ohm"] = r_load
        info["m_abc"] = applied
        reward = info["reward_task"] * (1.0 - self.reward_gamma)
        return obs, reward, False, self.steps >= self.episode_steps, info

    def _measure(self) -> tuple[np.ndarray, dict]:
        """Noisy measurement, observation and the physical signals (info) at the current angle."""
        noise = self._noise_rng.normal(0.0, self.params.noise_std_v, 3) if self.noise else None
        obs, info = measure(self.plant.v_abc, self.plant.i_abc, noise, self._park, self.v_ref_dq0, self.params)
        info["v_ref_dq0"] = self.v_ref_dq0
        info["reward_task"], info["reward_noise_free"] = float(info["reward_task"]), float(info["reward_noise_free"])
        return obs, info
