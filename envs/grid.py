"""Grid benchmark: inverter + LC filter + resistive load (SPEC section 2).

`GridPlant` is the physics only (abc frame, volts and amperes, no RL); `GridEnv` adds the
dq0 frame, dead time, measurement noise, load source, normalisation and the task reward.
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from envs.errors import InputError
from envs.frames import clip_unit, park_matrices
from envs.load import LoadProcess, LoadSource, check_resistances
from envs.wrappers import check_action


@dataclass(frozen=True)
class GridParams:
    inductance_h: float = 2.3e-3
    r_filter_ohm: float = 0.4
    capacitance_f: float = 10e-6
    r_capacitor_ohm: float = 1e-7
    v_dc: float = 600.0
    v_nom: float = 120.0 * math.sqrt(2.0)   # peak phase voltage, also the d reference
    f_hz: float = 60.0
    ts_s: float = 1e-4
    i_nom: float = 12.0                      # random initial current range
    i_lim: float = 16.0                      # current normalisation
    v_lim: float = 285.0                     # voltage normalisation
    noise_std_v: float = 0.4                 # measurement noise (standard deviation) on voltages


def _zoh_coefficients(r, p: GridParams, xp):
    """Phi and Gamma entries of one phase, written once for two backends.

    `xp` is `cmath` (a python float r: one balanced load, the single-env hot path) or `numpy`
    (an array r: a batch). The closed form expm(A t) = e^{s t} [cosh(q t) I + sinh(q t)/q (A - s I)],
    s = tr(A)/2, q = sqrt(s^2 - det A), is evaluated in complex arithmetic so that the
    oscillating (q imaginary) and the overdamped case need no branch.
    """
    L, C, rc, t = p.inductance_h, p.capacitance_f, p.r_capacitor_ohm, p.ts_s
    a11 = -(p.r_filter_ohm + r * rc / (r + rc)) / L
    a12 = -r / ((r + rc) * L)
    a21 = r / ((r + rc) * C)
    a22 = -1.0 / ((r + rc) * C)
    s = 0.5 * (a11 + a22)
    det = a11 * a22 - a12 * a21
    q = xp.sqrt(s * s - det + 0j)
    q = q + (q == 0) * 1e-300  # sinh(q t)/q -> t as q -> 0
    c = xp.cosh(q * t).real
    sh = (xp.sinh(q * t) / q).real
    e = xp.exp(s * t + 0j).real
    phi00, phi01 = e * (c + sh * (a11 - s)), e * sh * a12
    phi10, phi11 = e * sh * a21, e * (c + sh * (a22 - s))
    # Gamma = A^-1 (Phi - I) B with B = [v_DC / (2 L), 0]
    b1 = p.v_dc / (2.0 * L)
    gamma0 = (a22 * (phi00 - 1.0) - a12 * phi10) * b1 / det
    gamma1 = (-a21 * (phi00 - 1.0) + a11 * phi10) * b1 / det
    return phi00, phi01, phi10, phi11, gamma0, gamma1


def zoh_discretise(r_load_ohm: np.ndarray | float, p: GridParams = GridParams()) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of one phase for load resistances `r_load_ohm`.

    Continuous model per phase, state x = [i, v], input m (modulation):
        L di/dt = m v_DC/2 - R_f i - v_n,   C dv/dt = i - v_n/R,   v_n = R (v + R_c i)/(R + R_c)
    Returns Phi (..., 2, 2) and Gamma (..., 2) with x+ = Phi x + Gamma m.
    """
    phi00, phi01, phi10, phi11, gamma0, gamma1 = _zoh_coefficients(np.asarray(r_load_ohm, dtype=float), p, np)
    phi = np.stack([np.stack([phi00, phi01], -1), np.stack([phi10, phi11], -1)], -2)
    return phi, np.stack([gamma0, gamma1], -1)


class GridPlant:
    """Three decoupled single-phase LC filters with resistive loads, batched over environments.

    State arrays have shape batch_shape + (3,) in the abc frame: inductor currents [A] and
    capacitor voltages [V]. `step` applies the modulation `m_abc` (in [-1, 1], phase voltage
    m v_DC/2) for one sampling period ts with the load `r_load_ohm` held over the step.
    """

    def __init__(self, params: GridParams = GridParams(), batch_shape: tuple[int, ...] = ()):
        self.params = params
        self.batch_shape = tuple(batch_shape)
        self.i_abc = np.zeros(self.batch_shape + (3,))
        self.v_abc = np.zeros(self.batch_shape + (3,))

    def reset(self, i_abc: np.ndarray | None = None, v_abc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        shape = self.batch_shape + (3,)
        self.i_abc = np.broadcast_to(np.zeros(shape) if i_abc is None else np.asarray(i_abc, float), shape).copy()
        self.v_abc = np.broadcast_to(np.zeros(shape) if v_abc is None else np.asarray(v_abc, float), shape).copy()
        return self.i_abc.copy(), self.v_abc.copy()

    def step(self, m_abc: np.ndarray, r_load_ohm: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        check_resistances(r_load_ohm, "GridPlant.step")
        if isinstance(r_load_ohm, (float, int)):
            coefficients = _zoh_coefficients(float(r_load_ohm), self.params, cmath)
        else:
            coefficients = _zoh_coefficients(np.asarray(r_load_ohm, dtype=float), self.params, np)
        phi00, phi01, phi10, phi11, gamma0, gamma1 = coefficients
        i, v = self.i_abc, self.v_abc
        # x+ = Phi x + Gamma m, per phase
        self.i_abc = phi00 * i + phi01 * v + gamma0 * m_abc
        self.v_abc = phi10 * i + phi11 * v + gamma1 * m_abc
        return self.i_abc.copy(), self.v_abc.copy()


def voltage_tracking_reward(v_ref_dq0: np.ndarray, v_dq0: np.ndarray, v_lim: float, gamma: float) -> np.ndarray:
    """Mean root error r_v = -(1 - gamma)/3 sum_{d,q,0} sqrt(|v* - v| / v_lim), over the last axis."""
    return -(1.0 - gamma) / 3.0 * np.sqrt(np.abs(v_ref_dq0 - v_dq0) / v_lim).sum(axis=-1)


class GridEnv(gym.Env):
    """Voltage control of the inverter-fed LC filter in the rotating dq0 frame.

    Observation (float32, normalised): [i_dq0/i_lim (3), v_dq0/v_lim (3), v*_dq0/v_lim (3)];
    the voltages are the noisy measurements. The last `n_tracked` pairs (v, v*) are what the
    feature wrapper builds errors from.
    Action: dq0 modulation in [-1, 1]^3, transformed to abc with the observation's angle,
    clipped per phase, applied one step later (dead time; zeros first).
    Reward: `voltage_tracking_reward` on the measured voltage with discount `reward_gamma`.
    Episodes end by truncation after `episode_steps`.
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
        self.plant = GridPlant(params)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(9,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self._omega_ts = 2.0 * math.pi * params.f_hz * params.ts_s
        self.v_ref_dq0 = np.array([params.v_nom, 0.0, 0.0])
        self._reset_state()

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
        return self._park @ clip_unit(self._inverse_park @ u_dq0)

    def step(self, action: np.ndarray):
        action = check_action(action, self.action_space, "GridEnv")
        m_abc = clip_unit(self._inverse_park @ clip_unit(action))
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
        p = self.params
        v_abc_measured = self.plant.v_abc
        if self.noise:
            v_abc_measured = v_abc_measured + self._noise_rng.normal(0.0, p.noise_std_v, 3)
        # rows: measured v, true v, true i; one matrix product for the three transforms
        signals_dq0 = np.array([v_abc_measured, self.plant.v_abc, self.plant.i_abc]) @ self._park.T
        v_dq0_measured, v_dq0, i_dq0 = signals_dq0
        obs = np.concatenate([i_dq0 / p.i_lim, v_dq0_measured / p.v_lim, self.v_ref_dq0 / p.v_lim]).astype(np.float32)
        # evaluation metrics use gamma = 0 (SPEC section 5); the env reward applies reward_gamma
        measured_reward, true_reward = voltage_tracking_reward(self.v_ref_dq0, signals_dq0[:2], p.v_lim, 0.0)
        info = {
            "i_dq0": i_dq0, "v_dq0": v_dq0, "v_measured_dq0": v_dq0_measured, "v_ref_dq0": self.v_ref_dq0,
            "reward_task": float(measured_reward), "reward_noise_free": float(true_reward),
        }
        return obs, info
