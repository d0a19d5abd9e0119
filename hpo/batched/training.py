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
from envs.wrappers import SecConfig, penalty_scale
from hpo import agents, schema
from hpo.batched.learner import BatchedOUNoise, BatchedReplayBuffer, BatchedTD3
from hpo.batched.networks import optimizer_state
from hpo.runs import RunDirectory, RunRecord, run_id
from hpo.training import CURVE_COLUMNS, TrainingDiverged, check_device

BATCHED_BENCHMARKS = ("grid",)
BATCHED_ALGOS = ("ddpg", "td3")
T = TypeVar("T")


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
