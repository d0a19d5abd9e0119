"""Feature and SEC wrappers (docs/sec.md); both are plant-agnostic.

They wrap any env that follows the plant contract (envs.plant): observation ending with y then
y*, optional `saturate(u) -> u_applied` (otherwise the action box is the limit).

Agent stacks:  SEC-DDPG  TrackingFeatures(SecWrapper(plant))
               DDPG      TrackingFeatures(plant)

The math is pure functions over the trailing axis (`sec_step`, `sec_reward`, `action_penalty`,
`tracking_features`), shared with the batched wrappers of envs.vector, whose leading axis is the
env: the wrappers here and there only hold the state.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from envs.errors import InputError
from envs.plant import check_action, clip_unit


@dataclass(frozen=True)
class SecConfig:
    """SEC parameters; the decay starts are fractions of the training budget `total_steps`.

    No defaults: the hyperparameter schema (hpo/agents/schema.py) is their one home.
    """

    integrator_gain: float                 # T_I
    anti_windup_gain: float                # T_AW
    penalty_p: float                       # kappa_P
    penalty_i: float                       # kappa_I
    penalty_p_decay_start: float           # k_P0 / N
    penalty_i_decay_start: float           # k_I0 / N
    gamma: float                           # discount used in the penalty normalisation (1 - gamma)
    total_steps: int = 0                   # N; 0 means no training schedule: penalties off


def penalty_scale(kappa: float, decay_start: float, total_steps: int, step: int) -> float:
    """kappa(k): kappa until k0 = decay_start * N, then linear to 0 at the last step N."""
    if total_steps <= 0:
        return 0.0
    k0 = decay_start * total_steps
    if step <= k0:
        return kappa
    if step >= total_steps:
        return 0.0
    return kappa * (total_steps - step) / (total_steps - k0)


def penalty_weights(config: SecConfig | None, step: int) -> tuple[float, float]:
    """(kappa_P(k), kappa_I(k)) at training step k; (0, 0) without SEC."""
    if config is None:
        return 0.0, 0.0
    return (penalty_scale(config.penalty_p, config.penalty_p_decay_start, config.total_steps, step),
            penalty_scale(config.penalty_i, config.penalty_i_decay_start, config.total_steps, step))


def action_penalty(u: np.ndarray, kappa: float, gamma: float) -> np.ndarray:
    """SEC penalty r_q = -kappa (1 - gamma)/m sum_i sqrt(|u_q,i|) over the last axis (paper eq. sec_reward)."""
    return -kappa * (1.0 - gamma) / u.shape[-1] * np.sqrt(np.abs(u)).sum(axis=-1)


def sec_step(zeta: np.ndarray, action: np.ndarray, config: SecConfig,
             saturate: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One SEC step on `action` = [u_P, u_I] (last axis 2m): (u_P, u_I, the applied action, zeta+).

    zeta += T_I u_I; u = u_P + zeta; the plant gets sat(u); zeta += T_AW (sat(u) - u)."""
    m = zeta.shape[-1]
    u_p, u_i = action[..., :m], action[..., m:]
    zeta = zeta + config.integrator_gain * u_i
    u = u_p + zeta
    u_applied = saturate(u)
    zeta = zeta + config.anti_windup_gain * (u_applied - u)  # anti-windup, zero unless saturated
    return u_p, u_i, u_applied, zeta


def sec_reward(reward: np.ndarray | float, u_p: np.ndarray, u_i: np.ndarray, config: SecConfig,
               step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(r, r_P, r_I) at training step k: r = (r_task + r_P + r_I) / (1 + kappa_P(k) + kappa_I(k))."""
    kappa_p, kappa_i = penalty_weights(config, step)
    penalty_p = action_penalty(u_p, kappa_p, config.gamma)
    penalty_i = action_penalty(u_i, kappa_i, config.gamma)
    return (reward + penalty_p + penalty_i) / (1.0 + kappa_p + kappa_i), penalty_p, penalty_i


def tracking_features(obs: np.ndarray, memory: np.ndarray, past: np.ndarray,
                      n_tracked: int) -> tuple[np.ndarray, np.ndarray]:
    """phi = [plant obs, e = (y* - y)/2, action memory, past y] (float32) over the last axis, and the
    past measurements shifted by the current one (it is "past" from the next step on)."""
    r = n_tracked
    y, y_ref = obs[..., -2 * r: -r], obs[..., -r:]
    features = np.concatenate([obs, (y_ref - y) / 2.0, memory, past], axis=-1).astype(np.float32)
    if past.shape[-1]:
        past = np.concatenate([y, past[..., :-r]], axis=-1)
    return features, past


class SecWrapper(gym.Wrapper):
    """Integral action state augmentation: the agent outputs [u_P, u_I] in [-1, 1]^{2m}.

    Per step: zeta += T_I u_I; u = u_P + zeta; zeta += T_AW (sat(u) - u); the plant gets sat(u).
    The reward becomes (r_task + r_P + r_I) / (1 + kappa_P(k) + kappa_I(k)) with k the global
    training step (`training_step`, counted here and settable by the trainer).
    `info["action_memory"]` = [u_P, zeta] is what the feature wrapper shows the agent.
    """

    def __init__(self, env: gym.Env, config: SecConfig):
        super().__init__(env)
        inner = env.action_space
        if not isinstance(inner, gym.spaces.Box) or len(inner.shape) != 1:
            raise InputError("SecWrapper needs a 1-d Box action space")
        self.config = config
        self.m = inner.shape[0]
        self._low, self._high = inner.low.astype(float), inner.high.astype(float)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2 * self.m,), dtype=np.float32)
        self._saturate = getattr(env.unwrapped, "saturate", None)
        self.zeta = np.zeros(self.m)
        self.training_step = 0

    def set_training_step(self, step: int) -> None:
        self.training_step = int(step)

    def reset(self, **kwargs):
        self.zeta = np.zeros(self.m)
        obs, info = self.env.reset(**kwargs)
        info["action_memory"] = np.zeros(2 * self.m)
        return obs, info

    def step(self, action: np.ndarray):
        action = clip_unit(check_action(action, self.action_space, "SecWrapper"))
        u_p, u_i, u_applied, self.zeta = sec_step(self.zeta, action, self.config, self._apply_limit)
        obs, reward, terminated, truncated, info = self.env.step(u_applied)
        reward, penalty_p, penalty_i = sec_reward(reward, u_p, u_i, self.config, self.training_step)
        self.training_step += 1
        info.update(penalty_p=float(penalty_p), penalty_i=float(penalty_i), zeta=self.zeta.copy(),
                    u_applied=u_applied, action_memory=np.concatenate([u_p, self.zeta]))
        return obs, float(reward), terminated, truncated, info

    def _apply_limit(self, u: np.ndarray) -> np.ndarray:
        return self._saturate(u) if self._saturate is not None else np.clip(u, self._low, self._high)


class TrackingFeatures(gym.Wrapper):
    """Feature function phi: [plant obs, e = (y* - y)/2, previous action memory, past y (xi steps)].

    The action memory is the inner env's `info["action_memory"]` when it provides one (SEC:
    [u_P, zeta]) and otherwise the previous action (plain DDPG). Everything starts at zero.
    """

    def __init__(self, env: gym.Env, past_measurements: int = 5):
        super().__init__(env)
        if past_measurements < 0:
            raise InputError(f"past_measurements must be >= 0, got {past_measurements}")
        self.xi = int(past_measurements)
        self.r = int(env.unwrapped.n_tracked)
        self.n_memory = int(env.action_space.shape[0])
        n_plant = env.observation_space.shape[0]
        size = n_plant + self.r + self.n_memory + self.r * self.xi
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self._memory = np.zeros(self.n_memory)
        self._past = np.zeros(self.r * self.xi)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._memory = np.zeros(self.n_memory)
        self._past = np.zeros(self.r * self.xi)
        return self._features(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._memory = info["action_memory"] if "action_memory" in info else clip_unit(np.asarray(action, dtype=float))
        return self._features(obs), reward, terminated, truncated, info

    def _features(self, obs: np.ndarray) -> np.ndarray:
        features, self._past = tracking_features(obs, self._memory, self._past, self.r)
        return features
