"""A population: members of different configurations (one RunSpec and seed each, e.g. the
(trial, seed) pairs of a study) trained as one batched computation, each member the agent it is
alone, bit for bit, whatever its batchmates, the population size, its slot and when it joined.

A member is SB3's DDPG (or TD3) for its own spec and seed, as hpo.agents.batched.fit_batched trains
it: its own initial weights, random streams, env stack (its episode length, SEC settings and
observation size), replay buffer (its capacity), minibatch size, train_freq, learning-rate
schedule, gamma, tau, optimiser kind, LeakyReLU slopes and network widths and depths. Each
member has its own step counters: it starts at its `join_step` (a population tick), collects
its train_freq env steps, then takes as many gradient steps, and stops at its budget (its
last collection cut there, as every engine cuts it: hpo.agents.callbacks.ExactBudget).

Every member runs on its own clock. One population tick takes one gradient step of every member
in an update round (one population update over those members) and one env step of every
member collecting (actions from one batched actor forward); a member's own order is SB3's
(collect train_freq env steps, then take train_freq gradient steps), so which members share a
tick changes nobody's numbers, and members of different train_freq do not wait for each
other's rounds. Networks and optimisers are the padded, blocked ones of
hpo.agents.batched.population_networks and hpo.agents.batched.population_optim; a member that
does not update in a tick keeps its parameters, moments and counters exactly.

Studies train on it with `engine: population` (hpo.studies.population_objective: the seeds of
several trials as one population), sweeps with `--engine population` (hpo.sweeps.cell: cells of
any configurations and methods). What it does not do yet: refill a finished member's slot with
a new member (a member of a longer budget, or of fewer, longer update rounds, trains on while
the others' slots stay empty; a new member would have to fit the padded shapes and replay
capacity), mix DDPG and TD3 members, batch the members' envs (each steps its own one-env vector
env), or save checkpoints.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import nn

from hpo.agents import schema
from hpo.agents.batched.networks import WIDTH_QUANTUM
from hpo.agents.batched.population_networks import (
    MemberNet,
    PopulationMLP,
    PopulationShape,
    row_sums,
)
from hpo.agents.batched.population_optim import MemberOptimizer


@dataclass(frozen=True)
class Member:
    """One agent of a population: SB3's DDPG/TD3 for `spec` with `seed`, joining at tick `join_step`."""

    spec: schema.RunSpec
    seed: int
    join_step: int = 0


def linear_names(policy: nn.Module, prefix: str) -> list[str]:
    module = policy.get_submodule(prefix)
    return [f"{prefix}.{name}" for name, layer in module.named_modules() if isinstance(layer, nn.Linear)]


class PopulationTD3:
    """The actor, critics and targets of K members and SB3's TD3.train update, per member.

    Per member: gamma, tau, minibatch rows, learning rate, optimiser kind, slopes and widths.
    The members share the algorithm (DDPG or TD3: one critic or two, the policy delay, the
    target noise). Observations and actions come padded: obs (K, R, obs_width), actions
    (K, R, action_width), member k's own columns first.
    """

    def __init__(self, models: Sequence[OffPolicyAlgorithm], configs: Sequence[dict[str, Any]],
                 device: str = "cpu", noise_generators: Sequence[torch.Generator] | None = None):
        first = models[0]
        for model in models:
            if (model.policy_delay, model.target_policy_noise, model.target_noise_clip,
                    model.policy.critic.n_critics) != (first.policy_delay, first.target_policy_noise,
                                                       first.target_noise_clip, first.policy.critic.n_critics):
                raise ValueError("the members of a population share the algorithm (DDPG or TD3)")
        self.device = device
        self.policy_delay = first.policy_delay
        self.target_noise, self.target_noise_clip = first.target_policy_noise, first.target_noise_clip
        if self.target_noise_clip > 0 and noise_generators is None:
            raise ValueError("TD3's target-policy noise needs one torch.Generator per member")
        self.noise_generators = noise_generators
        self.obs_dims = [model.observation_space.shape[0] for model in models]
        self.action_dims = [model.action_space.shape[0] for model in models]
        actor_nets = [MemberNet((obs,), c["actor_neurons"], c["actor_layers"], act, c["actor_slope"])
                      for obs, act, c in zip(self.obs_dims, self.action_dims, configs)]
        critic_nets = [MemberNet((obs, act), c["critic_neurons"], c["critic_layers"], 1, c["critic_slope"])
                       for obs, act, c in zip(self.obs_dims, self.action_dims, configs)]
        actor_shape, critic_shape = PopulationShape.covering(actor_nets), PopulationShape.covering(critic_nets)
        self.obs_width, self.action_width = actor_shape.inputs[0], critic_shape.inputs[1]
        # the critic's observation group must be as wide as the actor's: both read the same rows
        critic_shape = PopulationShape((self.obs_width, self.action_width), critic_shape.hidden,
                                       critic_shape.layers, critic_shape.out_features)
        n_critics = first.policy.critic.n_critics
        self.actor, self.actor_target = (PopulationMLP(actor_shape, actor_nets, True, device) for _ in range(2))
        self.critics, self.critic_targets = ([PopulationMLP(critic_shape, critic_nets, False, device)
                                              for _ in range(n_critics)] for _ in range(2))
        self._roles = [("actor.mu", self.actor), ("actor_target.mu", self.actor_target)]
        self._roles += [(f"critic.qf{j}", net) for j, net in enumerate(self.critics)]
        self._roles += [(f"critic_target.qf{j}", net) for j, net in enumerate(self.critic_targets)]
        for k, model in enumerate(models):
            state = model.policy.state_dict()
            for prefix, net in self._roles:
                names = linear_names(model.policy, prefix)
                net.load_member(k, [state[f"{n}.weight"].to(device) for n in names],
                                [state[f"{n}.bias"].to(device) for n in names])
        kinds = [c["optimizer"] for c in configs]
        self.actor_optimizer = MemberOptimizer(self.actor.flat, kinds)
        self.critic_optimizers = [MemberOptimizer(critic.flat, kinds) for critic in self.critics]
        self.gamma = torch.tensor([c["gamma"] for c in configs], dtype=torch.float32, device=device)[:, None, None]
        self.tau = np.array([c["tau"] for c in configs], dtype=np.float64)
        self.n_updates = np.zeros(len(models), dtype=np.int64)

    @property
    def num_members(self) -> int:
        return len(self.obs_dims)

    def act(self, obs: torch.Tensor) -> np.ndarray:
        """Deterministic actions (K, action_width) for padded observations (K, obs_width), float32."""
        with torch.no_grad():
            return self.actor(obs[:, None, :])[:, 0].cpu().numpy()

    def _column(self, values: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(values, device=self.device).float()[:, None]

    def _polyak(self, sources: Sequence[PopulationMLP], targets: Sequence[PopulationMLP], active: np.ndarray) -> None:
        """SB3's polyak_update (target.mul_(1 - tau); add(target, param, alpha=tau)) per member; a
        member not active has tau 0, for which both ops are exact no-ops."""
        tau = np.where(active, self.tau, 0.0)
        one_minus_tau, tau = self._column(1 - tau), self._column(tau)
        for source, target in zip(sources, targets):
            target.flat.mul_(one_minus_tau).addcmul_(source.flat, tau)

    def _target_actions(self, actor_target: PopulationMLP, next_obs: torch.Tensor, members: np.ndarray,
                        rows: np.ndarray) -> torch.Tensor:
        next_actions = actor_target(next_obs)
        if self.target_noise_clip > 0:   # DDPG's noise, clipped to [-0, 0], is zero: not drawn
            noise = torch.zeros_like(next_actions)
            for i, (k, n) in enumerate(zip(members, rows)):
                m = self.action_dims[k]
                noise[i, :n, :m] = torch.empty((n, m)).normal_(0, self.target_noise, generator=self.noise_generators[k])
            next_actions = next_actions + noise.clamp(-self.target_noise_clip, self.target_noise_clip)
        return next_actions.clamp(-1, 1)

    @torch.no_grad()
    def update(self, obs, actions, next_obs, dones, rewards, members: np.ndarray, rows: np.ndarray,
               learning_rates: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """One gradient step of the members `members` (slots, ascending), member members[i] on
        the first rows[i] rows of its minibatch (obs[i], ...: (n, R, ...), the other rows
        ignored) with learning rate learning_rates[i]; the others keep everything. Returns
        per-member losses (n,) of the critics and of the actor, and which actors stepped (TD3's
        delay).

        The gradients are autograd's of SB3's losses over each member's own rows (the mean's
        1 / N with N = rows[i]), the padded rows contributing exact zeros. The members compute as
        a population of their own (PopulationMLP.subset): the same numbers, less work.
        """
        K = self.num_members
        active = np.zeros(K, dtype=bool)
        active[members] = True
        rates = np.zeros(K)
        rates[members] = learning_rates
        self.n_updates += active
        actor_active = active & (self.n_updates % self.policy_delay == 0)
        rows_t = torch.as_tensor(rows, device=self.device)
        mask = (torch.arange(obs.shape[1], device=self.device)[None, :] < rows_t[:, None]).to(obs.dtype)[:, :, None]
        n = rows_t.to(obs.dtype)
        inv_n = (torch.ones(len(rows), dtype=obs.dtype, device=self.device) / n)[:, None, None]   # the mean's 1 / N
        ones = torch.ones((1, WIDTH_QUANTUM, obs.shape[1]), dtype=obs.dtype, device=self.device)
        gamma = self.gamma[torch.as_tensor(members, device=self.device)]

        actor_target = self.actor_target.subset(members)
        next_input = torch.cat([next_obs, self._target_actions(actor_target, next_obs, members, rows)], dim=-1)
        next_q = torch.cat([target.subset(members)(next_input)[..., :1] for target in self.critic_targets], dim=-1)
        next_q = next_q.min(dim=-1, keepdim=True).values
        target_q = rewards + (1 - dones) * gamma * next_q
        current_input = torch.cat([obs, actions], dim=-1)
        critic_losses = 0
        for critic, optimizer in zip(self.critics, self.critic_optimizers):
            sub = critic.subset(members)
            out, saved = sub.forward(current_input, save=True)
            diff = (out[..., :1] - target_q) * mask
            critic_losses = critic_losses + row_sums(diff ** 2, ones)[:, 0] / n
            grad = torch.zeros_like(out)
            grad[..., :1] = inv_n * (2.0 * diff)
            sub.backward(grad, saved)
            critic.take_gradients(sub, members)
            optimizer.step(rates, active)

        # the actor's loss at the updated critic, whose weights are constants of it
        actor, critic = self.actor.subset(members), self.critics[0].subset(members)
        action, actor_saved = actor.forward(obs, save=True)
        out, critic_saved = critic.forward(torch.cat([obs, action], dim=-1), save=True)
        actor_losses = -(row_sums(out[..., :1] * mask, ones)[:, 0] / n)
        grad = torch.zeros_like(out)
        grad[..., :1] = (-inv_n) * mask
        grad_action = critic.backward(grad, critic_saved, params=False, input_group=1)
        actor.backward(grad_action, actor_saved)
        self.actor.take_gradients(actor, members)
        self.actor_optimizer.step(rates, actor_active)
        self._polyak(self.critics, self.critic_targets, actor_active)
        self._polyak([self.actor], [self.actor_target], actor_active)
        return critic_losses, actor_losses, actor_active[members]

    def policy_state_dict(self, k: int, names: dict[str, list[str]]) -> dict[str, torch.Tensor]:
        """Member k's SB3 policy state dict; `names`: the Linear layer names of each role (its
        SB3 policy's, e.g. from _linear_names)."""
        state = {}
        for prefix, net in self._roles:
            for name, (weight, bias) in zip(names[prefix], net.member_layers(k)):
                state[f"{name}.weight"], state[f"{name}.bias"] = weight.cpu(), bias.cpu()
        return state


class PopulationReplayBuffer:
    """Each member's replay buffer (its own capacity) as one tensor (K, capacity, fields):
    obs (obs_width), action (action_width), next_obs, done, reward; a member's columns first."""

    def __init__(self, capacities: Sequence[int], obs_width: int, action_width: int, device: str):
        widths = (obs_width, action_width, obs_width, 1, 1)
        self.columns = np.cumsum((0,) + widths)
        self.capacities = np.asarray(capacities)
        self.data = torch.zeros((len(capacities), int(self.capacities.max()), int(self.columns[-1])),
                                dtype=torch.float32, device=device)
        self.pos = np.zeros(len(capacities), dtype=np.int64)
        self.full = np.zeros(len(capacities), dtype=bool)
        self._offsets = torch.arange(len(capacities), device=device)[:, None] * self.data.shape[1]

    def size(self, k: int) -> int:
        return int(self.capacities[k]) if self.full[k] else int(self.pos[k])

    def add(self, k: int, obs, action, next_obs, done, reward) -> None:
        row = torch.zeros(self.data.shape[-1], dtype=torch.float32)
        for (a, _), values in zip(zip(self.columns[:-1], self.columns[1:]), (obs, action, next_obs, [done], [reward])):
            values = np.asarray(values, dtype=np.float32).reshape(-1)
            row[a:a + len(values)] = torch.as_tensor(values)
        self.data[k, self.pos[k]] = row.to(self.data.device)
        self.pos[k] += 1
        if self.pos[k] == self.capacities[k]:
            self.full[k], self.pos[k] = True, 0

    def get(self, members: np.ndarray, indices: np.ndarray) -> tuple[torch.Tensor, ...]:
        """(obs, actions, next_obs, dones, rewards), each (n, R, width): row indices[i] of
        member members[i]'s buffer."""
        offsets = self._offsets[torch.as_tensor(members, device=self.data.device)]
        rows = (torch.as_tensor(indices, device=self.data.device) + offsets).reshape(-1)
        batch = self.data.view(-1, self.data.shape[-1]).index_select(0, rows).view(*indices.shape, -1)
        return tuple(batch[..., a:b] for a, b in zip(self.columns[:-1], self.columns[1:]))
