"""The training loop of a batch (SB3's learn for K seeds in lockstep), its learning curves, the
run directories of its seeds and the retraining without diverged seeds."""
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

from envs import vector
from envs.errors import InputError
from envs.registry import get_benchmark
from envs.wrappers import SecConfig
from hpo.agents import build, schema
from hpo.agents.batched.learner import BatchedOUNoise, BatchedReplayBuffer, BatchedTD3
from hpo.agents.batched.networks import optimizer_state
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.curve import CURVE_COLUMNS, SUMMED, curve_row
from hpo.agents.device import check_device
from hpo.agents.rundir import RunDirectory, RunRecord, run_id

T = TypeVar("T")


def check_batch(spec: schema.RunSpec, seeds: Sequence[int]) -> list[int]:
    """The seeds of a batch of `spec` (distinct, each a valid seed); InputError for what the
    engine does not train."""
    schema.check_batched_supported(spec.benchmark, spec.algo)
    seeds = [schema.check_seed(seed) for seed in seeds]
    if not seeds:
        raise InputError("seeds: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"seeds must be distinct, got {seeds[:20]}{' ...' if len(seeds) > 20 else ''}")
    if len(seeds) > schema.MAX_BATCH:
        raise InputError(f"{len(seeds)} seeds: a batch trains at most {schema.MAX_BATCH}")
    build.check_replay_memory(spec, len(seeds))
    return seeds


def make_vector_training_env(spec: schema.RunSpec, num_seeds: int):
    """The batched build.make_training_env: K plant envs as the benchmark's vector env, SEC
    (sec-ddpg), features."""
    config, benchmark = spec.config, get_benchmark(spec.benchmark)
    plants = [benchmark.make_plant_env(episode_steps=config["episode_steps"], reward_gamma=config["gamma"])
              for _ in range(num_seeds)]
    return vector.wrap_for_agent(benchmark.make_vector_env(plants), past_measurements=config["past_measurements"],
                                 sec=build.sec_config(config, spec.method, spec.steps))


def build_sb3_model(spec: schema.RunSpec, seed: int, device: str) -> OffPolicyAlgorithm:
    env = build.make_training_env(spec.benchmark, spec.config, spec.method, spec.steps)
    return build.build_model(spec.config, env, algo=spec.algo, seed=seed, total_steps=spec.steps, device=device)


class BatchedCurves:
    """hpo.agents.callbacks.LearningCurve for K seeds in lockstep: per seed the same rows, columns and
    numbers (the wall time aside), the episode still running at the end as a `partial` row.

    The loss columns are what SB3's logger holds at the row: the means over the last update call
    (TD3: the actor's only if that call had a delayed step), and nothing (NaN) after the logger
    dumps, which SB3's learn does after every LOG_INTERVAL-th episode, until the next call.
    """

    LOG_INTERVAL = 4   # OffPolicyAlgorithm.learn's default log_interval, which train() keeps

    def __init__(self, num_seeds: int, sec: SecConfig | None, learning_rate: Callable[[], float],
                 wall_s: Callable[[], float]):
        self.rows: list[list[dict[str, Any]]] = [[] for _ in range(num_seeds)]
        self.sec, self.learning_rate, self.wall_s = sec, learning_rate, wall_s
        self._clear_sums()
        self._clear_losses()
        self.step_count = 0

    def _clear_sums(self) -> None:
        self._sums = {key: np.zeros(len(self.rows)) for key in SUMMED}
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
        learning_rate, wall_s = self.learning_rate(), self.wall_s()
        return [curve_row(episode=len(self.rows[k]) + 1, step=self.step_count, length=self._length, partial=partial,
                          sums={key: float(sums[k]) for key, sums in self._sums.items()}, sec=self.sec,
                          losses={key: float(losses[k]) for key, losses in self.losses.items()},
                          learning_rate=learning_rate, wall_s=wall_s)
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
    named by hpo.agents.rundir.run_id (none with out_root None).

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
    schema.check_threads(torch_threads, "torch_threads")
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
    """The training loop (SB3's learn with train_freq (f, "step") and gradient_steps = -1, the last
    collection cut at the budget as hpo.agents.callbacks.ExactBudget cuts SB3's).

    `on_progress(steps)`, if given, runs every twentieth of the steps (e.g. a sweep's
    progress_steps for its running cells, as hpo.agents.training.train's eval_callback does there).
    """
    loop = _Loop(spec, check_batch(spec, seeds), device)
    bar = None
    if progress:
        import sys

        from tqdm import tqdm
        bar = tqdm(total=spec.steps, desc=f"{spec.benchmark} {spec.method} seeds {loop.seeds[0]}..{loop.seeds[-1]} "
                   "(batched)", unit="step", dynamic_ncols=True, file=sys.stderr, disable=None)
    report_every = max(1, spec.steps // 20)
    train_freq, learning_starts = spec.config["train_freq"], spec.config["learning_starts"]
    while loop.t < spec.steps:
        chunk = min(train_freq, spec.steps - loop.t)    # the last one ends at the budget (ExactBudget)
        for _ in range(chunk):
            loop.env_step()
            if bar is not None:
                bar.update(1)
            if on_progress is not None and loop.t % report_every == 0:
                on_progress(loop.t)
        if loop.t > learning_starts:
            loop.update(chunk)
    if bar is not None:
        bar.close()
    loop.training.num_timesteps = loop.t
    loop.training.wall_s = time.perf_counter() - loop.start_time
    return loop.training


class _Loop:
    """fit_batched's state between its two halves, written as SB3's collect_rollouts (`env_step`)
    and train (`update`) are: the learner, env, noise, replay and curves of the batch."""

    def __init__(self, spec: schema.RunSpec, seeds: list[int], device: str):
        config, total = spec.config, spec.steps
        self.spec, self.seeds, self.config = spec, seeds, config
        self.start_time = time.perf_counter()
        # SB3's initial weights of each seed, and its torch stream from there (TD3's target noise)
        models, generators = [], []
        for seed in seeds:
            models.append(build_sb3_model(spec, seed, "cpu"))
            generators.append(torch.Generator().set_state(torch.get_rng_state()))
        self.learner = BatchedTD3(models, config, device, generators)
        self.template = models[0].policy   # serves SB3's action (un)scaling
        self.venv = make_vector_training_env(spec, len(seeds))
        action_dim = self.venv.single_action_space.shape[0]
        self.warmup_spaces = [copy.deepcopy(self.venv.single_action_space) for _ in seeds]
        for space, seed in zip(self.warmup_spaces, seeds):
            space.seed(seed)
        self.rngs = [np.random.RandomState(seed) for seed in seeds]
        self.noise = BatchedOUNoise(self.rngs, action_dim, config["noise_stiffness"], config["noise_diffusion"],
                                    self.venv.unwrapped.ts_s)
        self.buffer = BatchedReplayBuffer(len(seeds), schema.buffer_samples(config["buffer_size"], total),
                                          self.venv.single_observation_space.shape[0], action_dim, device)
        self.schedule = build.learning_rate_schedule(config)
        self.curves = BatchedCurves(len(seeds), build.sec_config(config, spec.method, total),
                                    lambda: self.learner.actor_optimizer.param_groups[0]["lr"],
                                    lambda: time.perf_counter() - self.start_time)
        self.training = BatchedTraining(spec, seeds, self.learner, self.curves)
        self.obs, _ = self.venv.reset(seed=seeds)
        self.t, self.progress_remaining = 0, 1.0

    def env_step(self) -> None:
        """One env step of every seed (SB3's _sample_action, then _store_transition)."""
        t, seeds = self.t, self.seeds
        if t < self.config["learning_starts"]:
            unscaled = np.stack([space.sample() for space in self.warmup_spaces])
        else:
            unscaled = self.template.unscale_action(self.learner.act(self.obs))
        scaled = np.clip(self.template.scale_action(unscaled) + self.noise(), -1, 1)
        actions = self.template.unscale_action(scaled)
        _check_finite(actions, "action", seeds, t)
        self.venv.set_training_step(t)
        new_obs, rewards, terminated, truncated, info = self.venv.step(actions)
        _check_finite(rewards, "reward", seeds, t)
        self.t = t = t + 1
        rewards32 = rewards.astype(np.float32)  # DummyVecEnv's reward buffer is float32
        done = bool(truncated[0] or terminated[0])  # lockstep: all episodes end together
        self.curves.step(rewards32, info, done, t)
        # next_obs is the terminal observation; done = terminated only
        self.buffer.add(self.obs, new_obs, scaled, rewards32, terminated & ~truncated)
        self.obs = new_obs
        if done:
            self.training.episodes += 1
            self.obs, _ = self.venv.reset()
            self.noise.reset()
        self.progress_remaining = 1.0 - float(t) / float(self.spec.steps)

    def update(self, gradient_steps: int) -> None:
        """`gradient_steps` updates of every seed (SB3's train with gradient_steps = -1)."""
        self.learner.set_learning_rate(float(self.schedule(self.progress_remaining)))
        critic_losses, actor_losses = [], []
        for _ in range(gradient_steps):
            batch = self.buffer.get(self.buffer.sample_indices(self.rngs, self.config["batch_size"]))
            critic_loss, actor_loss = self.learner.update(*batch)
            critic_losses.append(critic_loss)
            if actor_loss is not None:
                actor_losses.append(actor_loss)
        self.curves.log_losses(critic_losses, actor_losses)
        # once per update call, as hpo.agents.callbacks.LossGuard: a non-finite loss stays non-finite
        _check_finite(torch.stack(critic_losses + actor_losses, dim=1).cpu().numpy(), "loss", self.seeds, self.t)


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
