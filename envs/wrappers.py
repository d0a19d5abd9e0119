"""Feature and SEC wrappers (SPEC section 1); both are plant-agnostic.

They wrap any env that follows the plant contract (envs.plant): observation ending with y then
y*, optional `saturate(u) -> u_applied` (otherwise the action box is the limit).

Agent stacks:  SEC-DDPG  TrackingFeatures(SecWrapper(plant))
               DDPG      TrackingFeatures(plant)
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from envs.errors import InputError
from envs.plant import check_action, clip_unit


@dataclass(frozen=True)
class SecConfig:
    """SEC parameters; the decay starts are fractions of the training budget `total_steps`.

    No defaults: the hyperparameter schema (hpo/schema.py) is their one home.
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


def action_penalty(u: np.ndarray, kappa: float, gamma: float) -> float:
    """SEC penalty r_q = -kappa (1 - gamma)/m sum_i sqrt(|u_q,i|)  (paper eq. sec_reward)."""
    return float(-kappa * (1.0 - gamma) / u.size * np.sqrt(np.abs(u)).sum())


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
        c = self.config
        action = clip_unit(check_action(action, self.action_space, "SecWrapper"))
        u_p, u_i = action[: self.m], action[self.m:]
        self.zeta = self.zeta + c.integrator_gain * u_i
        u = u_p + self.zeta
        u_applied = self._saturate(u) if self._saturate is not None else np.clip(u, self._low, self._high)
        self.zeta = self.zeta + c.anti_windup_gain * (u_applied - u)  # anti-windup, zero unless saturated
        obs, reward, terminated, truncated, info = self.env.step(u_applied)

        kappa_p = penalty_scale(c.penalty_p, c.penalty_p_decay_start, c.total_steps, self.training_step)
        kappa_i = penalty_scale(c.penalty_i, c.penalty_i_decay_start, c.total_steps, self.training_step)
        penalty_p = action_penalty(u_p, kappa_p, c.gamma)
        penalty_i = action_penalty(u_i, kappa_i, c.gamma)
        reward = (reward + penalty_p + penalty_i) / (1.0 + kappa_p + kappa_i)
        self.training_step += 1
        info.update(penalty_p=penalty_p, penalty_i=penalty_i, zeta=self.zeta.copy(),
                    u_applied=u_applied, action_memory=np.concatenate([u_p, self.zeta]))
        return obs, reward, terminated, truncated, info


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
        r = self.r
        y, y_ref = obs[-2 * r: -r], obs[-r:]
        features = np.concatenate([obs, (y_ref - y) / 2.0, self._memory, self._past]).astype(np.float32)
        if self.xi:
            # shift in the current measurement: it is "past" from the next step on
            self._past = np.concatenate([y, self._past[:-r]])
        return features
