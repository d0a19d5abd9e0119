"""The learner of K seeds: per-seed OU noise and replay (one tensor with a seed axis), and SB3's
TD3.train update over the stacked networks (hpo.agents.batched.networks)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import polyak_update

from hpo.agents import build
from hpo.agents.batched.networks import StackedMLP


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
        optimizer_class = build.OPTIMIZERS[config["optimizer"]]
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
