"""Batched multi-seed DDPG (and TD3): K seeded agents of one configuration trained as one computation.

This is stable-baselines3's DDPG as `hpo.agents.build_model` builds it, detail for detail (SB3
2.x: OffPolicyAlgorithm.learn / collect_rollouts / _sample_action / _store_transition,
TD3.train with DDPG's settings, ReplayBuffer.sample, OrnsteinUhlenbeckActionNoise), for K
seeds at once (issue 12). Seed k is the agent SB3 trains with seed k:
  * initial weights: SB3's model for seed k is built and its weights are stacked;
  * random streams, drawn in SB3's order: numpy's legacy RandomState(k) (SB3 seeds the global
    one) gives the OU noise (one normal per action dimension per env step) and the minibatch
    indices (per gradient step); a Box seeded k gives the uniform warm-up actions; the env is
    reset with seed k first, then continues its own stream (DummyVecEnv);
  * each env step: a uniform action while k < learning_starts, else the actor's; SB3's
    scale/unscale round trip, + OU noise, clipped to [-1, 1]; the transition is stored with
    next_obs = the terminal observation and done = terminated, so a truncated episode
    bootstraps (SB3's timeout handling); the noise restarts from 0 with each episode;
  * every train_freq env steps, once k > learning_starts: the learning rate of the schedule at
    progress 1 - k/N, then as many gradient steps as env steps were collected
    (gradient_steps = -1), each: critic to r + (1 - done) gamma Q'(s', mu'(s')), actor to
    max Q(s, mu(s)), Polyak update of the critic's then the actor's target;
  * the SEC penalty schedule kappa(k) on the global step k (as hpo.training.SecSchedule).

Stacking: a layer is W (K, out, in) and b (K, out); products over the seed axis are batched
matmuls (`stacked_linear`); a network's layers are views of one flat tensor. The update's
gradients are written out rather than taken by autograd (`StackedMLP.backward`,
`BatchedTD3.update`): autograd's ops in autograd's order, so the same float32 numbers, without
building a graph for every step; with the hidden activations computed in place, an update at
K = 8 takes 28 % less time than through autograd (3.59 vs 4.97 ms, medians of 5 runs side by
side on the 2-core development machine). The optimisers are torch.optim's over the stacked tensors: Adam, RMSprop and SGD are elementwise
with a step count common to all seeds (every seed updates at the same steps), so one optimiser
over stacked tensors is K independent optimisers. Losses are summed over seeds; the gradient of
the sum with respect to seed k's parameters is seed k's own.

Each seed ends as a normal run directory (hpo.runs.RunDirectory: config.json, curve.csv,
model.zip, status.json with engine "batched" and the batch's seeds) holding a normal SB3 model,
so `sec-hpo evaluate --agent DIR` works.
The grid benchmark only (its plant is batched: envs.vector); DDPG and TD3; no checkpoints.
"""
from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import polyak_update
from torch import nn

from envs import vector
from envs.errors import InputError
from envs.registry import get_benchmark
from envs.testcases import TestCase, TestResult, control_metrics
from envs.wrappers import SecConfig, penalty_scale
from hpo import agents, schema
from hpo.runs import RunDirectory, RunRecord, run_id
from hpo.training import CURVE_COLUMNS, TrainingDiverged, check_device

BATCHED_BENCHMARKS = ("grid",)
BATCHED_ALGOS = ("ddpg", "td3")
T = TypeVar("T")


# --- stacked networks ----------------------------------------------------------------------------

def stacked_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """nn.Linear for each seed: x (K, B, in), weight (K, out, in), bias (K, out) -> (K, B, out).

    A layer with one output is computed as W x^T: that is the product order torch's nn.Linear
    takes for one output on the CPU, so seed k's numbers do not depend on K and equal SB3's
    (measured bit for bit; the other order rounds differently).
    """
    if weight.shape[1] == 1:
        return torch.baddbmm(bias[:, :, None], weight, x.transpose(1, 2)).transpose(1, 2)
    return torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))


class StackedMLP:
    """K copies of one SB3 MLP (Linear, LeakyReLU(slope), ..., Linear[, Tanh]) as stacked tensors,
    with its forward and backward written out (no autograd graph).

    All parameters live in one flat tensor, `flat`: layer by layer, weight (K, out, in) then bias
    (K, out), each block contiguous; the layers are views of it (`params`), and its gradient
    `grad` (also `flat.grad`, for the optimiser) is laid out alike (`grads`). Its optimiser and
    its Polyak update are then a few elementwise ops on one tensor rather than a few per layer:
    the same numbers (every op is elementwise).

    `backward` is what autograd runs through stacked_linear, leaky_relu_ and tanh, op for op:
    the same kernels on the same operands in the same order (baddbmm's input and weight
    gradients as bmm products, the bias gradient as the sum over the batch, aten's
    leaky_relu_backward of the in-place op and tanh_backward), so the same float32 numbers
    (test_batched checks them bit for bit), without building and walking a graph. One
    exception, also exact: a one-output layer's input gradient is the outer product g W, whose
    every element is a single product, rather than (W^T g^T)^T, which would need a transposing
    copy. The hidden layers' activations are computed in place, which also saves time.
    `names` are the SB3 state-dict keys of the layers (e.g. "actor.mu.0"), so a seed's weights
    go back into its SB3 policy unchanged.
    """

    def __init__(self, names: list[str], weights: list[torch.Tensor], biases: list[torch.Tensor],
                 slope: float, squash: bool):
        if slope <= 0:
            raise ValueError(f"slope = {slope}: the in-place LeakyReLU needs a positive slope")
        self.names, self.slope, self.squash = names, slope, squash
        parts = [p for pair in zip(weights, biases) for p in pair]   # SB3's order: weight, bias per layer
        self.shapes = [p.shape for p in parts]
        self.flat = torch.cat([p.detach().reshape(-1) for p in parts])
        self.grad = torch.zeros_like(self.flat)
        self.flat.grad = self.grad
        # views, valid for good: the optimiser and the Polyak update write `flat` in place
        self.params, self.grads = self.tensors(self.flat), self.tensors(self.grad)

    @classmethod
    def from_policies(cls, policies: Sequence[nn.Module], prefix: str, slope: float, squash: bool,
                      device: str) -> "StackedMLP":
        module = policies[0].get_submodule(prefix)
        names = [f"{prefix}.{name}" for name, layer in module.named_modules() if isinstance(layer, nn.Linear)]
        states = [policy.state_dict() for policy in policies]

        def stack(key: str) -> torch.Tensor:
            return torch.stack([state[key] for state in states]).to(device)

        return cls(names, [stack(f"{n}.weight") for n in names], [stack(f"{n}.bias") for n in names], slope, squash)

    def tensors(self, flat: torch.Tensor | None = None) -> list[torch.Tensor]:
        """`flat` (default: the parameters; or a tensor laid out like them, e.g. an optimiser's
        moment) as the layers' tensors, in SB3's order (weight, bias per layer)."""
        flat = self.flat if flat is None else flat
        chunks = flat.split([shape.numel() for shape in self.shapes])
        return [chunk.view(shape) for chunk, shape in zip(chunks, self.shapes)]

    def forward(self, x: torch.Tensor, save: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x (K, B, in) -> (K, B, out), and (`save`) what `backward` needs: each layer's input,
        then the output. (The parameters do not require gradients: nothing builds a graph.)"""
        last = len(self.params) // 2 - 1
        saved = [x]
        for j in range(last + 1):
            h = stacked_linear(x, self.params[2 * j], self.params[2 * j + 1])
            if j < last:
                # in place: with a positive slope the output has the sign of the input, so the
                # backward can read it (aten's self_is_result), as autograd does for leaky_relu_
                x = torch.nn.functional.leaky_relu_(h, self.slope)
                if save:
                    saved.append(x)
        out = torch.tanh(h) if self.squash else h
        return out, saved + [out] if save else []

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[0]

    def backward(self, grad: torch.Tensor, saved: list[torch.Tensor], params: bool = True,
                 inputs: bool = False) -> torch.Tensor | None:
        """From the gradient of the output (K, B, out): the parameters' gradients into `grad`
        (`params`; overwritten, not accumulated) and (`inputs`) the input's gradient, returned."""
        *saved, out = saved
        g = torch.ops.aten.tanh_backward(grad, out) if self.squash else grad
        for j in range(len(self.params) // 2 - 1, -1, -1):
            weight, x = self.params[2 * j], saved[j]
            if params:
                grad_weight, grad_bias = self.grads[2 * j], self.grads[2 * j + 1]
                if weight.shape[1] == 1:      # baddbmm(b, W, x^T)^T
                    g_t = g.transpose(1, 2)
                    torch.bmm(g_t, x, out=grad_weight)
                    torch.sum(g_t, 2, out=grad_bias)
                else:                         # baddbmm(b, x, W^T)
                    grad_weight.copy_(torch.bmm(x.transpose(1, 2), g).transpose(1, 2))
                    torch.sum(g, 1, out=grad_bias)
            if j == 0 and not inputs:
                return None
            g_x = torch.bmm(g, weight)
            if j == 0:
                return g_x
            g = torch.ops.aten.leaky_relu_backward.grad_input(g_x, x, self.slope, True, grad_input=g_x)
        return None

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        out = {}
        for j, name in enumerate(self.names):
            out[f"{name}.weight"] = self.params[2 * j][k].cpu().clone()
            out[f"{name}.bias"] = self.params[2 * j + 1][k].cpu().clone()
        return out


def optimizer_state(optimizer: torch.optim.Optimizer, nets: Sequence[StackedMLP], k: int,
                    template: dict[str, Any]) -> dict[str, Any]:
    """Seed k's slice of the optimizer over the nets' flat parameters, in the layout of `template`
    (its SB3 optimizer's state_dict: one entry per layer tensor), so that a saved model resumes
    with its own moments."""
    def layer_values(net: StackedMLP, value: Any) -> list[Any]:
        # a moment, laid out like the parameters, as seed k's layer tensors; the step count is shared
        if not torch.is_tensor(value):
            return [value] * len(net.shapes)
        value = value.detach()
        if not value.ndim:
            return [value.cpu().clone() for _ in net.shapes]
        return [layer[k].cpu().clone() for layer in net.tensors(value)]

    state: dict[int, dict[str, Any]] = {}
    index = 0   # SB3's parameter index: the nets' layer tensors one after the other
    for net in nets:
        values = {key: layer_values(net, value) for key, value in optimizer.state.get(net.flat, {}).items()}
        for j in range(len(net.shapes)):
            if values:
                state[index] = {key: layers[j] for key, layers in values.items()}
            index += 1
    groups = [{**group, "lr": optimizer.param_groups[0]["lr"]} for group in template["param_groups"]]
    return {"state": state, "param_groups": groups}


# --- per-seed random streams, noise and replay ------------------------------------------------------

class BatchedOUNoise:
    """SB3's OrnsteinUhlenbeckActionNoise for each seed, each drawing from its own RandomState.

    x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, 1), mu = 0, in float64; returned as float32.
    """

    def __init__(self, rngs: list[np.random.RandomState], n_actions: int, theta: float, sigma: float, dt: float):
        self.rngs, self.n_actions = rngs, n_actions
        self._theta, self._dt = theta, dt
        self._mu, self._sigma = np.zeros(n_actions), np.full(n_actions, sigma)
        self.noise_prev = np.zeros((len(rngs), n_actions))

    def __call__(self) -> np.ndarray:
        normal = np.stack([rng.normal(size=self.n_actions) for rng in self.rngs])
        noise = (self.noise_prev + self._theta * (self._mu - self.noise_prev) * self._dt
                 + self._sigma * np.sqrt(self._dt) * normal)
        self.noise_prev = noise
        return noise.astype(np.float32)

    def reset(self) -> None:
        self.noise_prev = np.zeros_like(self.noise_prev)


class BatchedReplayBuffer:
    """One replay buffer per seed, as one tensor with a seed axis: (K, capacity, fields).

    The fields of a transition are columns side by side (obs, action, next_obs, done, reward),
    so storing a step is one write and a minibatch is one gather. `done` holds SB3's
    dones * (1 - timeouts), i.e. terminated: a truncation is not terminal.
    """

    def __init__(self, num_seeds: int, capacity: int, obs_dim: int, action_dim: int, device: str):
        widths = (obs_dim, action_dim, obs_dim, 1, 1)
        self.columns = np.cumsum((0,) + widths)
        self.capacity = capacity
        self.data = torch.zeros((num_seeds, capacity, int(self.columns[-1])), dtype=torch.float32, device=device)
        self.pos, self.full = 0, False
        # seed k's rows start at k * capacity in the flattened (K * capacity, fields) view
        self._seed_offsets = torch.arange(num_seeds, device=device)[:, None] * capacity

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs, next_obs, actions, rewards, dones) -> None:
        """One transition per seed (numpy arrays with a leading seed axis)."""
        row = np.concatenate([obs, actions, next_obs, dones[:, None], rewards[:, None]], axis=1, dtype=np.float32)
        self.data[:, self.pos] = torch.as_tensor(row, device=self.data.device)
        self.pos += 1
        if self.pos == self.capacity:
            self.full, self.pos = True, 0

    def sample_indices(self, rngs: list[np.random.RandomState], batch_size: int) -> np.ndarray:
        """The rows SB3's ReplayBuffer.sample draws, per seed from its own stream.

        SB3 then draws the env column, randint(0, 1): a range of one value takes nothing from
        numpy's stream, so it is left out here.
        """
        return np.stack([rng.randint(0, len(self), size=batch_size) for rng in rngs])

    def get(self, indices: np.ndarray) -> tuple[torch.Tensor, ...]:
        """(obs, actions, next_obs, dones, rewards), each (K, batch, width), of the rows `indices`."""
        # one index_select on the flattened tensor: 4x faster than indexing with (seed, row) pairs
        rows = (torch.as_tensor(indices, device=self.data.device) + self._seed_offsets).reshape(-1)
        batch = self.data.view(-1, self.data.shape[-1]).index_select(0, rows).view(*indices.shape, -1)
        return tuple(batch[..., a:b] for a, b in zip(self.columns[:-1], self.columns[1:]))


# --- the learner ------------------------------------------------------------------------------------

class BatchedTD3:
    """Stacked actor, critics and targets of K seeds and SB3's TD3.train update.

    SB3's DDPG is TD3 with one critic, policy_delay 1 and the target-policy noise clipped to
    [-0, 0]; the settings are read from the seeds' SB3 models, so one class serves both. TD3's
    target noise comes from `noise_generators`, one torch.Generator per seed holding the state
    SB3's global torch generator had when its model was built (SB3 draws nothing else from it).
    """

    def __init__(self, models: Sequence[OffPolicyAlgorithm], config: dict[str, Any], device: str = "cpu",
                 noise_generators: Sequence[torch.Generator] | None = None):
        first = models[0]
        self.device = device
        self.gamma, self.tau = config["gamma"], config["tau"]
        self.policy_delay = first.policy_delay
        self.target_noise, self.target_noise_clip = first.target_policy_noise, first.target_noise_clip
        if self.target_noise_clip > 0 and noise_generators is None:
            raise ValueError("TD3's target-policy noise needs one torch.Generator per seed")
        self.noise_generators = noise_generators
        policies = [model.policy for model in models]
        actor_slope, critic_slope = config["actor_slope"], config["critic_slope"]
        self.actor = StackedMLP.from_policies(policies, "actor.mu", actor_slope, True, device)
        self.actor_target = StackedMLP.from_policies(policies, "actor_target.mu", actor_slope, True, device)
        n_critics = first.policy.critic.n_critics
        self.critics = [StackedMLP.from_policies(policies, f"critic.qf{j}", critic_slope, False, device)
                        for j in range(n_critics)]
        self.critic_targets = [StackedMLP.from_policies(policies, f"critic_target.qf{j}", critic_slope, False, device)
                               for j in range(n_critics)]
        optimizer_class = agents.OPTIMIZERS[config["optimizer"]]
        # the lr is set from the schedule before every update, as SB3 does
        self.actor_optimizer = optimizer_class([self.actor.flat], lr=config["learning_rate"])
        self.critic_optimizer = optimizer_class(self.critic_parameters(), lr=config["learning_rate"])
        self.n_updates = 0

    def critic_parameters(self) -> list[torch.Tensor]:
        """In SB3's order: qf0's, then qf1's (ContinuousCritic.parameters()), as flat tensors."""
        return [critic.flat for critic in self.critics]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (K, m) for observations (K, obs_dim), float32."""
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)[:, None, :]
            return self.actor(x)[:, 0].cpu().numpy()

    def set_learning_rate(self, lr: float) -> None:
        for optimizer in (self.actor_optimizer, self.critic_optimizer):
            for group in optimizer.param_groups:
                group["lr"] = lr

    def _target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        next_actions = self.actor_target(next_obs)
        if self.target_noise_clip > 0:   # DDPG's noise, clipped to [-0, 0], is zero: not drawn
            shape = next_actions.shape[1:]
            noise = torch.stack([torch.empty(shape).normal_(0, self.target_noise, generator=g)
                                 for g in self.noise_generators]).to(self.device)
            next_actions = next_actions + noise.clamp(-self.target_noise_clip, self.target_noise_clip)
        return next_actions.clamp(-1, 1)

    @torch.no_grad()
    def update(self, obs, actions, next_obs, dones, rewards) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One gradient step of every seed on its minibatch (K, B, ...); per-seed losses (K,)
        of the critics and (on the delayed steps, else None) of the actor.

        The losses are summed over seeds, so the gradient with respect to seed k's parameters
        is seed k's own. Their gradients are autograd's, op for op: for the critic's
        mean((q - y)^2) over the batch's N rows, (1 / N) * (2 (q - y)) (mean's then pow's
        backward); for the actor's -mean(Q), -1 / N; then the networks' `backward`.
        """
        self.n_updates += 1
        next_input = torch.cat([next_obs, self._target_actions(next_obs)], dim=-1)
        next_q = torch.cat([target(next_input) for target in self.critic_targets], dim=-1)
        next_q = next_q.min(dim=-1, keepdim=True).values
        target_q = rewards + (1 - dones) * self.gamma * next_q
        current_input = torch.cat([obs, actions], dim=-1)
        inv_n = torch.ones((), dtype=obs.dtype, device=obs.device) / obs.shape[1]   # the mean's 1 / N, N = B x 1
        critic_losses = 0
        for critic in self.critics:
            q, saved = critic.forward(current_input, save=True)
            diff = q - target_q
            critic_losses = critic_losses + (diff ** 2).mean(dim=(1, 2))
            critic.backward(inv_n * (2.0 * diff), saved)
        self.critic_optimizer.step()
        if self.n_updates % self.policy_delay:
            return critic_losses, None

        # the critic's weights are constants of the actor's loss: only its input carries a gradient
        action, actor_saved = self.actor.forward(obs, save=True)
        q, critic_saved = self.critics[0].forward(torch.cat([obs, action], dim=-1), save=True)
        actor_losses = -q.mean(dim=(1, 2))
        grad_input = self.critics[0].backward((-inv_n).expand_as(q), critic_saved, params=False, inputs=True)
        self.actor.backward(grad_input[..., obs.shape[-1]:], actor_saved)
        self.actor_optimizer.step()
        polyak_update(self.critic_parameters(), [target.flat for target in self.critic_targets], self.tau)
        polyak_update([self.actor.flat], [self.actor_target.flat], self.tau)
        return critic_losses, actor_losses

    def policy_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        state = {}
        for net in (self.actor, self.actor_target, *self.critics, *self.critic_targets):
            state.update(net.state_dict(k))
        return state


# --- training ---------------------------------------------------------------------------------------

def check_supported(benchmark: str, algo: str) -> None:
    """InputError for a benchmark or algorithm the engine does not train."""
    if benchmark not in BATCHED_BENCHMARKS:
        raise InputError(f"the batched engine trains benchmark {', '.join(BATCHED_BENCHMARKS)} only, got "
                         f"{benchmark!r} (its plant steps one env at a time; use the sb3 engine)")
    if algo not in BATCHED_ALGOS:
        raise InputError(f"the batched engine trains algo {', '.join(BATCHED_ALGOS)} only, got {algo!r}")


def check_batch(spec: schema.RunSpec, seeds: Sequence[int]) -> list[int]:
    """The seeds of a batch of `spec` (distinct, each a valid seed); InputError for what the
    engine does not train."""
    check_supported(spec.benchmark, spec.algo)
    seeds = [schema.check_seed(seed) for seed in seeds]
    if not seeds:
        raise InputError("seeds: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"seeds must be distinct, got {seeds}")
    return seeds


def make_vector_training_env(spec: schema.RunSpec, num_seeds: int):
    """The batched agents.make_training_env: K grid envs, SEC (sec-ddpg), features."""
    config, benchmark = spec.config, get_benchmark(spec.benchmark)
    plants = [benchmark.make_plant_env(episode_steps=config["episode_steps"], reward_gamma=config["gamma"])
              for _ in range(num_seeds)]
    return vector.wrap_for_agent(vector.VectorGridEnv(plants), past_measurements=config["past_measurements"],
                                 sec=agents.sec_config(config, spec.method, spec.steps))


def build_sb3_model(spec: schema.RunSpec, seed: int, device: str) -> OffPolicyAlgorithm:
    env = agents.make_training_env(spec.benchmark, spec.config, spec.method, spec.steps)
    return agents.build_model(spec.config, env, algo=spec.algo, seed=seed, total_steps=spec.steps, device=device)


class BatchedCurves:
    """hpo.training.LearningCurve for K seeds in lockstep: per seed the same rows, columns and
    numbers (the wall time aside), the episode still running at the end as a `partial` row.

    The loss columns are what SB3's logger holds at the row: the means over the last update call
    (TD3: the actor's only if that call had a delayed step), and nothing (NaN) after the logger
    dumps, which SB3's learn does after every LOG_INTERVAL-th episode, until the next call.
    """

    _SUMMED = ("reward", "reward_task", "reward_noise_free", "penalty_p", "penalty_i")
    LOG_INTERVAL = 4   # OffPolicyAlgorithm.learn's default log_interval, which train() keeps

    def __init__(self, num_seeds: int, sec: SecConfig | None, learning_rate: Callable[[], float],
                 wall_s: Callable[[], float]):
        self.rows: list[list[dict[str, Any]]] = [[] for _ in range(num_seeds)]
        self.sec, self.learning_rate, self.wall_s = sec, learning_rate, wall_s
        self._clear_sums()
        self._clear_losses()
        self.step_count = 0

    def _clear_sums(self) -> None:
        self._sums = {key: np.zeros(len(self.rows)) for key in self._SUMMED}
        self._length = 0

    def _clear_losses(self) -> None:
        self.losses = {"actor_loss": np.full(len(self.rows), np.nan), "critic_loss": np.full(len(self.rows), np.nan)}

    def log_losses(self, critic: list[torch.Tensor], actor: list[torch.Tensor]) -> None:
        """One update call's per-step losses (each (K,)), as TD3.train records their means."""
        self.losses["critic_loss"] = torch.stack(critic).double().mean(dim=0).cpu().numpy()
        if actor:
            self.losses["actor_loss"] = torch.stack(actor).double().mean(dim=0).cpu().numpy()

    def step(self, rewards: np.ndarray, info: dict, done: bool, step: int) -> None:
        zeros = np.zeros(len(self.rows))
        self._sums["reward"] += rewards
        self._sums["reward_task"] += info["reward_task"]
        self._sums["reward_noise_free"] += info["reward_noise_free"]
        self._sums["penalty_p"] += info.get("penalty_p", zeros)
        self._sums["penalty_i"] += info.get("penalty_i", zeros)
        self._length += 1
        self.step_count = step
        if done:
            for k, row in enumerate(self._rows(partial=False)):
                self.rows[k].append(row)
            self._clear_sums()
            if len(self.rows[0]) % self.LOG_INTERVAL == 0:
                self._clear_losses()

    def _rows(self, partial: bool) -> list[dict[str, Any]]:
        common = {"step": self.step_count, "length": self._length, "partial": partial}
        for name in ("p", "i"):
            common[f"kappa_{name}"] = 0.0 if self.sec is None else penalty_scale(
                getattr(self.sec, f"penalty_{name}"), getattr(self.sec, f"penalty_{name}_decay_start"),
                self.sec.total_steps, self.step_count)
        common["learning_rate"], common["wall_s"] = self.learning_rate(), round(self.wall_s(), 3)
        return [{"episode": len(self.rows[k]) + 1, **common,
                 **{key: float(sums[k]) / self._length for key, sums in self._sums.items()},
                 **{key: float(losses[k]) for key, losses in self.losses.items()}}
                for k in range(len(self.rows))]

    def frame(self, k: int) -> pd.DataFrame:
        rows = self.rows[k] + [self._rows(partial=True)[k]] if self._length else self.rows[k]
        return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


@dataclass
class BatchedTraining:
    """Everything train_batched needs between the env loop and the run directories."""

    spec: schema.RunSpec
    seeds: list[int]
    learner: BatchedTD3
    curves: BatchedCurves
    num_timesteps: int = 0
    episodes: int = 0
    wall_s: float = 0.0


def train_batched(spec: schema.RunSpec, seeds: Sequence[int], out_root: str | Path | None, *, device: str = "cpu",
                  progress: bool = True, torch_threads: int = 1) -> list[Path]:
    """Train one agent per seed of `spec` as one batch; one run directory per seed under out_root,
    named by hpo.runs.run_id (none with out_root None).

    Everything is checked before the first write. Returns the run directories. Raises
    TrainingDiverged naming the seeds on a non-finite action, reward or loss.
    """
    seeds = check_batch(spec, seeds)
    run_dirs = [] if out_root is None else [Path(out_root) / run_id(spec, seed) for seed in seeds]
    return train_batched_into(spec, seeds, run_dirs, device=device, progress=progress, torch_threads=torch_threads)


def train_batched_into(spec: schema.RunSpec, seeds: Sequence[int], run_dirs: Sequence[str | Path], *,
                       device: str = "cpu", progress: bool = True, torch_threads: int = 1,
                       on_progress: Callable[[int], None] | None = None) -> list[Path]:
    """train_batched with the run directory of each seed given (e.g. a sweep cell's; none: []);
    `on_progress(steps)` as in fit_batched."""
    seeds = check_batch(spec, seeds)
    device = check_device(device)
    if torch_threads < 1:
        raise InputError(f"torch_threads = {torch_threads} must be >= 1")
    if run_dirs and len(run_dirs) != len(seeds):
        raise ValueError(f"{len(run_dirs)} run directories for {len(seeds)} seeds")
    runs = [RunDirectory(Path(path)) for path in run_dirs]

    def refuse_existing() -> None:
        for run in runs:
            if run.exists():
                raise InputError(f"{run.path} already holds a training run; choose another --out")

    for run in runs:
        run.check_writable()
    refuse_existing()     # before the locks: they create the directories
    torch.set_num_threads(torch_threads)
    with contextlib.ExitStack() as locks:
        for run in runs:
            locks.enter_context(run.lock())
        refuse_existing()     # one started by another process since
        for run, seed in zip(runs, seeds):
            run.create(RunRecord.new(spec, seed=seed, torch_threads=torch_threads, device=device))
        training = fit_batched(spec, seeds, device=device, progress=progress, on_progress=on_progress)
        for k, run in enumerate(runs):
            # RunRecord says what ran; how it was computed goes beside the progress
            status = {"steps_done": training.num_timesteps, "finished": True, "episodes": training.episodes,
                      "wall_s": round(training.wall_s, 3),
                      "steps_per_s": round(training.num_timesteps / max(training.wall_s, 1e-9), 2),
                      "engine": "batched", "batch_seeds": seeds}
            run.finish(to_sb3_model(training, k, device), training.curves.frame(k), status)
    return [run.path for run in runs]


def fit_batched(spec: schema.RunSpec, seeds: Sequence[int], device: str = "cpu",
                progress: bool = False, on_progress: Callable[[int], None] | None = None) -> BatchedTraining:
    """The training loop (SB3's learn with train_freq (f, "step") and gradient_steps = -1).

    `on_progress(steps)`, if given, runs every twentieth of the steps (e.g. a sweep's
    progress_steps for its running cells, as hpo.training.train's eval_callback does there).
    """
    seeds = check_batch(spec, seeds)
    config, total = spec.config, spec.steps
    start_time = time.perf_counter()
    # SB3's initial weights of each seed, and its torch stream from there (TD3's target noise)
    models, generators = [], []
    for seed in seeds:
        models.append(build_sb3_model(spec, seed, "cpu"))
        generators.append(torch.Generator().set_state(torch.get_rng_state()))
    learner = BatchedTD3(models, config, device, generators)
    template = models[0].policy   # serves SB3's action (un)scaling
    del models

    venv = make_vector_training_env(spec, len(seeds))
    action_dim = venv.single_action_space.shape[0]
    warmup_spaces = [copy.deepcopy(venv.single_action_space) for _ in seeds]
    for space, seed in zip(warmup_spaces, seeds):
        space.seed(seed)
    rngs = [np.random.RandomState(seed) for seed in seeds]
    noise = BatchedOUNoise(rngs, action_dim, config["noise_stiffness"], config["noise_diffusion"],
                           venv.unwrapped.ts_s)
    buffer = BatchedReplayBuffer(len(seeds), schema.buffer_samples(config["buffer_size"], total),
                                 venv.single_observation_space.shape[0], action_dim, device)
    schedule = agents.learning_rate_schedule(config)
    curves = BatchedCurves(len(seeds), agents.sec_config(config, spec.method, total),
                           lambda: learner.actor_optimizer.param_groups[0]["lr"],
                           lambda: time.perf_counter() - start_time)
    training = BatchedTraining(spec, seeds, learner, curves)

    bar = None
    if progress:
        import sys

        from tqdm import tqdm
        bar = tqdm(total=total, desc=f"{spec.benchmark} {spec.method} seeds {seeds[0]}..{seeds[-1]} (batched)",
                   unit="step", dynamic_ncols=True, file=sys.stderr, disable=None)
    obs, _ = venv.reset(seed=seeds)
    train_freq, learning_starts = config["train_freq"], config["learning_starts"]
    report_every = max(1, total // 20)
    t = 0
    progress_remaining = 1.0
    while t < total:
        for _ in range(train_freq):
            # _sample_action
            if t < learning_starts:
                unscaled = np.stack([space.sample() for space in warmup_spaces])
            else:
                unscaled = template.unscale_action(learner.act(obs))
            scaled = np.clip(template.scale_action(unscaled) + noise(), -1, 1)
            actions = template.unscale_action(scaled)
            _check_finite(actions, "action", seeds, t)
            venv.set_training_step(t)
            new_obs, rewards, terminated, truncated, info = venv.step(actions)
            _check_finite(rewards, "reward", seeds, t)
            t += 1
            rewards32 = rewards.astype(np.float32)  # DummyVecEnv's reward buffer is float32
            done = bool(truncated[0] or terminated[0])  # lockstep: all episodes end together
            curves.step(rewards32, info, done, t)
            # _store_transition: next_obs is the terminal observation; done = terminated only
            buffer.add(obs, new_obs, scaled, rewards32, terminated & ~truncated)
            obs = new_obs
            if done:
                training.episodes += 1
                obs, _ = venv.reset()
                noise.reset()
            progress_remaining = 1.0 - float(t) / float(total)
            if bar is not None:
                bar.update(1)
            if on_progress is not None and t % report_every == 0:
                on_progress(t)
        if t > learning_starts:
            learner.set_learning_rate(float(schedule(progress_remaining)))
            critic_losses, actor_losses = [], []
            for _ in range(train_freq):
                batch = buffer.get(buffer.sample_indices(rngs, config["batch_size"]))
                critic_loss, actor_loss = learner.update(*batch)
                critic_losses.append(critic_loss)
                if actor_loss is not None:
                    actor_losses.append(actor_loss)
            curves.log_losses(critic_losses, actor_losses)
            # once per update call, as hpo.training.LossGuard: a non-finite loss stays non-finite
            _check_finite(torch.stack(critic_losses + actor_losses, dim=1).cpu().numpy(), "loss", seeds, t)
    if bar is not None:
        bar.close()
    training.num_timesteps = t
    training.wall_s = time.perf_counter() - start_time
    return training


def train_dropping_diverged(train: Callable[[list[int]], T], seeds: Sequence[int]) -> tuple[T | None, dict[int, str]]:
    """`train(seeds)` (fit_batched, train_batched, ...); the seeds of a batch that diverge are left
    out and the others trained again, until a batch finishes. The engine couples no seeds, so a
    seed's result does not depend on which others share its batch.

    Returns train's result for the seeds that did not diverge (None if none is left) and, per
    diverged seed, why.
    """
    diverged: dict[int, str] = {}
    while True:
        left = [seed for seed in seeds if seed not in diverged]
        if not left:
            return None, diverged
        try:
            return train(left), diverged
        except TrainingDiverged as exc:
            if not exc.seeds:
                raise
            diverged.update({seed: str(exc) for seed in exc.seeds})


def _check_finite(values: np.ndarray, what: str, seeds: list[int], step: int) -> None:
    finite = np.isfinite(np.asarray(values, dtype=float).reshape(len(seeds), -1)).all(axis=1)
    if not finite.all():
        bad = [seed for seed, ok in zip(seeds, finite) if not ok]
        raise TrainingDiverged(f"seeds {bad}: non-finite {what} (after {step} steps)", seeds=bad)


def to_sb3_model(training: BatchedTraining, k: int, device: str = "cpu") -> OffPolicyAlgorithm:
    """Seed k as the SB3 model SB3 would have trained: weights, optimiser state, counters."""
    spec, learner = training.spec, training.learner
    model = build_sb3_model(spec, training.seeds[k], device)
    model.policy.load_state_dict(learner.policy_state_dict(k))
    for nets, net, optimizer in (([learner.actor], model.actor, learner.actor_optimizer),
                                 (learner.critics, model.critic, learner.critic_optimizer)):
        net.optimizer.load_state_dict(optimizer_state(optimizer, nets, k, net.optimizer.state_dict()))
    model.num_timesteps = training.num_timesteps
    model._n_updates = learner.n_updates
    model._episode_num = training.episodes
    model._current_progress_remaining = 1.0 - float(training.num_timesteps) / float(spec.steps)
    return model


# --- batched evaluation -----------------------------------------------------------------------------

def evaluate_batched(model: OffPolicyAlgorithm, record_or_spec: RunRecord | schema.RunSpec,
                     test_case: TestCase) -> TestResult:
    """hpo.evaluation.evaluate_model with the test case's episodes run as one batch (DDPG/TD3).

    The episodes' plant envs come from the test case itself (make_env, one per episode seed) and
    are stepped by VectorGridEnv under the agent's batched stack (SEC without penalties, the
    trained xi); the metrics are those TestCase.run computes. The episodes of a test case have
    one length (VectorGridEnv's lockstep).
    """
    spec = record_or_spec.spec if isinstance(record_or_spec, RunRecord) else record_or_spec
    if test_case.benchmark not in BATCHED_BENCHMARKS:
        raise InputError(f"batched evaluation runs benchmark {', '.join(BATCHED_BENCHMARKS)} only, "
                         f"got {test_case.benchmark!r}")
    seeds = [int(seed) for seed in test_case.episode_seeds]
    plants = vector.VectorGridEnv([test_case.make_env() for _ in seeds])
    venv = vector.wrap_for_agent(plants, past_measurements=spec.config["past_measurements"],
                                 sec=agents.sec_config(spec.config, spec.method, total_steps=0))
    obs, _ = venv.reset(seed=seeds)
    rewards, noise_free, errors = [], [], []
    done = False
    while not done:
        obs, _, terminated, truncated, info = venv.step(policy_actions(model.policy, obs))
        done = bool(terminated[0] or truncated[0])
        rewards.append(info["reward_task"])
        noise_free.append(info["reward_noise_free"])
        errors.append(info["tracking_error"])
    # (steps, episodes) -> (episodes, steps); errors (episodes, steps, axes)
    rewards, noise_free, errors = np.array(rewards).T, np.array(noise_free).T, np.stack(errors, axis=1)
    rms_error, offset = control_metrics(list(errors), test_case.metric, test_case.tracked_axes)
    return TestResult(
        test_case=test_case.name,
        mean_reward=float(np.mean([test_case.metric(r) for r in rewards])),
        mean_reward_noise_free=float(np.mean([test_case.metric(r) for r in noise_free])),
        rms_error=rms_error,
        offset=offset,
        window_rewards={name: float(rewards[0][a:b].mean()) for name, (a, b) in test_case.windows.items()},
        measurement_noise=bool(plants.has_measurement_noise),
    )


def policy_actions(policy: nn.Module, obs: np.ndarray) -> np.ndarray:
    """AgentController's deterministic action for each row of obs (E, obs_dim), bit for bit.

    The linear layers run row by row: for a batch torch picks another matmul kernel, whose
    float32 rounding the closed loop would carry into the metrics (~1e-9 over the HPO set).
    Activations are elementwise and run on the whole batch.
    """
    x = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        for layer in policy.actor.mu:
            x = torch.cat([layer(row) for row in x.split(1)]) if isinstance(layer, nn.Linear) else layer(x)
    return policy.unscale_action(x.cpu().numpy())
