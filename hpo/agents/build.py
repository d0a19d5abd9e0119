"""SB3 agents built from a validated config (hpo.agents.schema): DDPG (the paper's), TD3 and SAC.

SEC lives in the env (envs.wrappers.SecWrapper), so the agent is a plain SB3 algorithm; only
the policy class is ours, because the paper's networks need what SB3's stock policies lack and
must survive save/load (docs/hyperparameters.md): separate LeakyReLU slopes for actor and critic and the
scaled initial actor weights. Both are constructor arguments (policy_kwargs), so a loaded model
rebuilds the same architecture before its saved weights are restored. TD3's and SAC's own
settings (policy delay, target smoothing, entropy coefficient) are SB3's defaults.
"""
from __future__ import annotations

import dataclasses
import os
import pickle
import zipfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from envs.agent_env import make_agent_env
from envs.errors import InputError
from envs.wrappers import SecConfig
from hpo.agents.schema import RunSpec, buffer_samples
from hpo.common import files

ALGO_CLASSES: dict[str, type[OffPolicyAlgorithm]] = {"ddpg": DDPG, "td3": TD3, "sac": SAC}
OPTIMIZERS = {"Adam": torch.optim.Adam, "SGD": torch.optim.SGD, "RMSprop": torch.optim.RMSprop}


@dataclass(frozen=True)
class LearningRateSchedule:
    """alpha until the decay start, linear to the final rate at the decay end, then constant.

    Start and end are fractions of the budget N. SB3 calls a schedule with progress_remaining
    = 1 - k/N, so the step fraction is 1 - progress_remaining.
    """

    initial: float
    final: float
    decay_start: float
    decay_end: float

    def at_fraction(self, fraction: float) -> float:
        if fraction <= self.decay_start:
            return self.initial
        if fraction >= self.decay_end:
            return self.final
        w = (fraction - self.decay_start) / (self.decay_end - self.decay_start)
        return self.initial + w * (self.final - self.initial)

    def __call__(self, progress_remaining: float) -> float:
        return self.at_fraction(1.0 - progress_remaining)


def scale_actor_init_(actor: nn.Module, weight_scale: float, bias_scale: float) -> None:
    """Paper's initialisation: after the default init, weights *= chi_w and biases *= chi_b."""
    with torch.no_grad():
        for name, param in actor.named_parameters():
            param.mul_(bias_scale if name.endswith("bias") else weight_scale)


class PaperPolicyMixin:
    """LeakyReLU hidden layers with one slope for the actor and one for the critic, and the
    actor's initial parameters scaled (its target, where the algorithm has one, identical)."""

    def __init__(self, *args, actor_slope: float, critic_slope: float, actor_weight_scale: float,
                 actor_bias_scale: float, **kwargs):
        self.actor_slope, self.critic_slope = actor_slope, critic_slope
        self.actor_weight_scale, self.actor_bias_scale = actor_weight_scale, actor_bias_scale
        super().__init__(*args, **{**kwargs, "activation_fn": nn.LeakyReLU})

    def _build(self, lr_schedule) -> None:
        self.actor_kwargs["activation_fn"] = partial(nn.LeakyReLU, self.actor_slope)
        self.critic_kwargs["activation_fn"] = partial(nn.LeakyReLU, self.critic_slope)
        super()._build(lr_schedule)
        scale_actor_init_(self.actor, self.actor_weight_scale, self.actor_bias_scale)
        if getattr(self, "actor_target", None) is not None:
            self.actor_target.load_state_dict(self.actor.state_dict())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_slope=self.actor_slope, critic_slope=self.critic_slope,
                    actor_weight_scale=self.actor_weight_scale, actor_bias_scale=self.actor_bias_scale)
        return data


class PaperTD3Policy(PaperPolicyMixin, TD3Policy):
    """DDPG and TD3 policy with the paper's networks."""


class PaperSACPolicy(PaperPolicyMixin, SACPolicy):
    """SAC policy with the paper's networks."""


POLICY_CLASSES = {"ddpg": PaperTD3Policy, "td3": PaperTD3Policy, "sac": PaperSACPolicy}


def sec_config(config: dict[str, Any], method: str, total_steps: int) -> SecConfig | None:
    """The SEC wrapper's parameters (None for plain DDPG). total_steps = 0: penalties off.

    SecConfig's fields are named as the schema's, so they are read from the validated config by
    name: the schema is the one home of their defaults.
    """
    if method != "sec-ddpg":
        return None
    names = [f.name for f in dataclasses.fields(SecConfig) if f.name != "total_steps"]
    return SecConfig(**{name: config[name] for name in names}, total_steps=total_steps)


def make_training_env(benchmark: str, config: dict[str, Any], method: str, total_steps: int) -> gym.Env:
    """The agent's training env: random initial states/references, reward discounted with gamma."""
    return make_agent_env(benchmark, episode_steps=config["episode_steps"],
                          past_measurements=config["past_measurements"],
                          sec=sec_config(config, method, total_steps), reward_gamma=config["gamma"])


def replay_bytes(spec: RunSpec, members: int = 1) -> int:
    """Bytes the replay buffer(s) of `members` agents of `spec` take: per transition observation,
    next observation, action, reward and done as float32 (SB3's layout, the batched engine's too)."""
    env = make_training_env(spec.benchmark, spec.config, spec.method, spec.steps)
    observation, action = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    env.close()
    return members * buffer_samples(spec.config["buffer_size"], spec.steps) * (2 * observation + action + 2) * 4


def physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):      # not a POSIX system that says
        return None


def check_replay_memory(spec: RunSpec, members: int = 1) -> None:
    """InputError, before anything is allocated or written, when the replay buffers would not fit
    into this machine's memory (`train --steps 1e14` once asked numpy for 9 PiB)."""
    need, have = replay_bytes(spec, members), physical_memory()
    if have is not None and need > have:
        capacity = buffer_samples(spec.config["buffer_size"], spec.steps)
        times = f" x {members} agents" if members > 1 else ""
        raise InputError(f"the replay buffer would take {need / 2**30:.1f} GiB ({capacity} transitions{times}), "
                         f"more than this machine's {have / 2**30:.1f} GiB of memory; train fewer steps or set a "
                         "smaller buffer_size")


def learning_rate_schedule(config: dict[str, Any]) -> LearningRateSchedule:
    return LearningRateSchedule(config["learning_rate"], config["final_learning_rate"],
                                config["lr_decay_start"], config["lr_decay_end"])


def action_noise(config: dict[str, Any], n_actions: int, ts_s: float) -> OrnsteinUhlenbeckActionNoise:
    """OU noise of the paper's eq. (OUprocess), mean 0: SB3's theta is the stiffness lambda."""
    return OrnsteinUhlenbeckActionNoise(mean=np.zeros(n_actions), sigma=np.full(n_actions, config["noise_diffusion"]),
                                        theta=config["noise_stiffness"], dt=ts_s)


def policy_kwargs(config: dict[str, Any]) -> dict[str, Any]:
    return dict(net_arch=dict(pi=[config["actor_neurons"]] * config["actor_layers"],
                              qf=[config["critic_neurons"]] * config["critic_layers"]),
                optimizer_class=OPTIMIZERS[config["optimizer"]],
                actor_slope=config["actor_slope"], critic_slope=config["critic_slope"],
                actor_weight_scale=config["actor_weight_scale"], actor_bias_scale=config["actor_bias_scale"])


def build_model(config: dict[str, Any], env: gym.Env, *, algo: str, seed: int, total_steps: int,
                device: str = "cpu") -> OffPolicyAlgorithm:
    """An untrained SB3 model for a validated config on `env` (from make_training_env)."""
    kwargs: dict[str, Any] = {}
    if algo in ("ddpg", "td3"):
        kwargs["action_noise"] = action_noise(config, env.action_space.shape[0], env.unwrapped.params.ts_s)
    return ALGO_CLASSES[algo](
        POLICY_CLASSES[algo], env,
        learning_rate=learning_rate_schedule(config),
        buffer_size=buffer_samples(config["buffer_size"], total_steps),
        learning_starts=config["learning_starts"],
        batch_size=config["batch_size"],
        tau=config["tau"],
        gamma=config["gamma"],
        # every train_freq env steps, as many gradient steps as env steps were collected (docs/hyperparameters.md,
        # updates)
        train_freq=(config["train_freq"], "step"),
        gradient_steps=-1,
        policy_kwargs=policy_kwargs(config),
        seed=seed,
        device=device,
        verbose=0,
        **kwargs,
    )


def load_model(path: str | Path, spec: RunSpec, *, seed: int = 0, device: str = "cpu") -> OffPolicyAlgorithm:
    """The trained model saved (SB3's `save`) at `path` by the run `spec` describes.

    SB3's `load` unpickles the file's ":serialized:" entries, which can run code; here the
    model is rebuilt from `spec` and only the weights are read (torch `weights_only`).
    InputError if the file is not such a model.
    """
    files.check_regular(path, files.MODEL_MAX)
    env = make_training_env(spec.benchmark, spec.config, spec.method, spec.steps)
    model = build_model(spec.config, env, algo=spec.algo, seed=seed, total_steps=spec.steps, device=device)
    try:
        model.set_parameters(str(path), exact_match=True, device=device)
    except (OSError, EOFError, ValueError, KeyError, RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a model of this run's configuration ({error_summary(exc)})") from None
    return model


def error_summary(exc: BaseException, limit: int = 200) -> str:
    """'Type: message' on one line and at most `limit` characters (torch's errors span lines)."""
    return f"{exc.__class__.__name__}: {' '.join(str(exc).split())}"[:limit]
