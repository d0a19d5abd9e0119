"""The population's training loop (hpo.agents.batched.population holds its learner and replay):
each member's own env stack, warm-up, noise and step counters, the population ticks and the
update rounds of the members due (see that module's docstring)."""
from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from envs.errors import InputError
from hpo.agents import build, schema
from hpo.agents.batched.learner import BatchedOUNoise
from hpo.agents.batched.population import Member, PopulationReplayBuffer, PopulationTD3, linear_names
from hpo.agents.batched.population_networks import (
    padded_contraction,
)
from hpo.agents.batched.training import BatchedCurves, _check_finite, build_sb3_model, make_vector_training_env
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.rundir import RunDirectory, RunRecord


class MemberDiverged(TrainingDiverged):
    """A member of a population diverged (non-finite action, reward or loss); `slot`: its slot."""

    def __init__(self, message: str, seed: int, slot: int):
        super().__init__(message, seeds=[seed])
        self.slot = slot


@dataclass
class MemberRun:
    """One member's loop state: SB3's learn for its spec and seed, stepped one env step at a time."""

    member: Member
    slot: int
    template: nn.Module                      # its SB3 policy: action (un)scaling
    venv: Any
    warmup: Any
    rng: np.random.RandomState
    noise: BatchedOUNoise
    schedule: build.LearningRateSchedule
    curves: BatchedCurves
    obs: np.ndarray
    names: dict[str, list[str]]
    learning_rate: float = 0.0
    num_timesteps: int = 0
    collected: int = 0
    chunk: int = 0           # env steps of the collection just completed: its gradient steps
    episodes: int = 0
    started: bool = False
    finished: bool = False
    progress_remaining: float = 1.0
    pending: int = 0                         # gradient steps left in its current update round (0: collecting)
    losses: dict[str, list[torch.Tensor]] = field(default_factory=lambda: {"critic": [], "actor": []})

    @property
    def config(self) -> dict[str, Any]:
        return self.member.spec.config


@dataclass
class PopulationTraining:
    members: list[MemberRun]
    learner: PopulationTD3
    buffer: PopulationReplayBuffer
    ticks: int = 0
    wall_s: float = 0.0
    update_calls: int = 0                    # population updates (one gradient step of the members in a round)
    member_updates: int = 0                  # gradient steps taken, all members
    rows: int = 0                            # minibatch rows those steps used
    padded_rows: int = 0                     # rows computed (each update pads to its widest member's grid)

    def stats(self) -> dict[str, float]:
        """How full the population's updates were: `fill`, the mean share of the members taking a
        gradient step per update; `row_padding`, rows computed per row used, minus 1."""
        calls = max(self.update_calls, 1)
        return {"members": len(self.members), "update_calls": self.update_calls,
                "fill": self.member_updates / calls / len(self.members),
                "row_padding": self.padded_rows / max(self.rows, 1) - 1.0}

    def policy_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        return self.learner.policy_state_dict(k, self.members[k].names)


def _setup(members: Sequence[Member], device: str, start_time: float) -> PopulationTraining:
    models, generators = [], []
    for member in members:
        schema.check_batched_supported(member.spec.benchmark, member.spec.algo)
        models.append(build_sb3_model(member.spec, member.seed, "cpu"))
        generators.append(torch.Generator().set_state(torch.get_rng_state()))
    learner = PopulationTD3(models, [m.spec.config for m in members], device, generators)
    runs = []
    for slot, (member, model) in enumerate(zip(members, models)):
        spec, config = member.spec, member.spec.config
        venv = make_vector_training_env(spec, 1)
        warmup = copy.deepcopy(venv.single_action_space)
        warmup.seed(member.seed)
        rng = np.random.RandomState(member.seed)
        noise = BatchedOUNoise([rng], venv.single_action_space.shape[0], config["noise_stiffness"],
                               config["noise_diffusion"], venv.unwrapped.ts_s)
        names = {prefix: linear_names(model.policy, prefix) for prefix, _ in learner._roles}
        run = MemberRun(member, slot, model.policy, venv, warmup, rng, noise, build.learning_rate_schedule(config),
                        None, None, names, learning_rate=config["learning_rate"])
        run.curves = BatchedCurves(1, build.sec_config(config, spec.method, spec.steps),
                                   lambda run=run: run.learning_rate, lambda: time.perf_counter() - start_time)
        runs.append(run)
    capacities = [schema.buffer_samples(m.spec.config["buffer_size"], m.spec.steps) for m in members]
    buffer = PopulationReplayBuffer(capacities, learner.obs_width, learner.action_width, device)
    return PopulationTraining(runs, learner, buffer)


def _padded_obs(training: PopulationTraining, collecting: list[MemberRun]) -> torch.Tensor:
    obs = torch.zeros((training.learner.num_members, training.learner.obs_width), dtype=torch.float32,
                      device=training.learner.device)
    for run in collecting:
        obs[run.slot, :run.obs.shape[1]] = torch.as_tensor(run.obs[0])
    return obs


def _env_step(training: PopulationTraining, run: MemberRun, policy_action: np.ndarray) -> bool:
    """fit_batched's env step for one member; True when its collection is complete (train_freq
    steps, or fewer where its budget ends first)."""
    config, template = run.config, run.template
    if run.num_timesteps < config["learning_starts"]:
        unscaled = np.stack([run.warmup.sample()])
    else:
        unscaled = template.unscale_action(policy_action[None, :training.learner.action_dims[run.slot]])
    scaled = np.clip(template.scale_action(unscaled) + run.noise(), -1, 1)
    actions = template.unscale_action(scaled)
    _check_finite(actions, "action", [run.member.seed], run.num_timesteps)
    run.venv.set_training_step(run.num_timesteps)
    new_obs, rewards, terminated, truncated, info = run.venv.step(actions)
    _check_finite(rewards, "reward", [run.member.seed], run.num_timesteps)
    run.num_timesteps += 1
    rewards32 = rewards.astype(np.float32)
    done = bool(truncated[0] or terminated[0])
    run.curves.step(rewards32, info, done, run.num_timesteps)
    training.buffer.add(run.slot, run.obs[0], scaled[0], new_obs[0], (terminated & ~truncated)[0], rewards32[0])
    run.obs = new_obs
    if done:
        run.episodes += 1
        run.obs, _ = run.venv.reset()
        run.noise.reset()
    run.progress_remaining = 1.0 - float(run.num_timesteps) / float(run.member.spec.steps)
    run.collected += 1
    if run.collected < config["train_freq"] and run.num_timesteps < run.member.spec.steps:
        return False
    run.chunk, run.collected = run.collected, 0    # the last collection ends at the budget
    return True


def _start_round(run: MemberRun) -> None:
    """The member's collection ended past its warm-up: as many gradient steps as it collected are
    due, at the learning rate of its progress now (SB3's train() after collect_rollouts)."""
    run.learning_rate = float(run.schedule(run.progress_remaining))
    run.losses = {"critic": [], "actor": []}
    run.pending = run.chunk


def _update_step(training: PopulationTraining, updating: list[MemberRun]) -> None:
    """One gradient step of every member in an update round, as one population update (each on
    its own minibatch rows, drawn from its own stream); a member whose round ends logs its losses."""
    members = np.array([run.slot for run in updating])
    rows = np.array([run.config["batch_size"] for run in updating])
    indices = np.zeros((len(updating), padded_contraction(int(rows.max()))), dtype=np.int64)
    training.update_calls += 1
    training.member_updates += len(updating)
    training.rows += int(rows.sum())
    training.padded_rows += indices.size
    for i, run in enumerate(updating):
        indices[i, :rows[i]] = run.rng.randint(0, training.buffer.size(run.slot), size=rows[i])
    critic_losses, actor_losses, actor_stepped = training.learner.update(
        *training.buffer.get(members, indices), members=members, rows=rows,
        learning_rates=np.array([run.learning_rate for run in updating]))
    for i, run in enumerate(updating):
        run.losses["critic"].append(critic_losses[i:i + 1])
        if actor_stepped[i]:
            run.losses["actor"].append(actor_losses[i:i + 1])
        run.pending -= 1
        if run.pending == 0:
            run.curves.log_losses(run.losses["critic"], run.losses["actor"])
            values = torch.stack(run.losses["critic"] + run.losses["actor"], dim=1).cpu().numpy()
            with _member(run):
                _check_finite(values, "loss", [run.member.seed], run.num_timesteps)
            run.finished = run.num_timesteps >= run.member.spec.steps


@contextlib.contextmanager
def _member(run: MemberRun):
    """A divergence inside as the member's own (MemberDiverged, with its slot)."""
    try:
        yield
    except MemberDiverged:
        raise
    except TrainingDiverged as exc:
        raise MemberDiverged(str(exc), run.member.seed, run.slot) from None


def fit_population(members: Sequence[Member], device: str = "cpu",
                   on_progress: Callable[[list[int]], None] | None = None) -> PopulationTraining:
    """Train the members as one population until each has its budget (spec.steps env steps, in
    train_freq collections, the last cut at the budget as fit_batched does). Member k sits in slot k.

    Each member runs on its own clock: one tick takes one gradient step of every member in an
    update round (one population update) and one env step of every member collecting (one
    batched actor forward). A member's own sequence (collect train_freq steps, take train_freq
    gradient steps, collect again) is SB3's; which members share a tick changes no member's
    numbers, and members of different train_freq keep the population's updates full instead of
    waiting for each other's rounds. `on_progress(steps)`, if given, runs about forty times with
    each slot's env steps so far (e.g. a sweep's progress_steps for its running cells)."""
    if not members:
        raise ValueError("a population needs at least one member")
    start_time = time.perf_counter()
    training = _setup(members, device, start_time)
    runs = training.members
    report_every = max(1, max(member.spec.steps for member in members) // 20)
    while not all(run.finished for run in runs):
        for run in runs:
            if not run.started and training.ticks >= run.member.join_step:
                run.started = True
                run.obs, _ = run.venv.reset(seed=[run.member.seed])
        # one op per member and tick: those in a round step their update, the others their env
        updating = [run for run in runs if run.pending > 0]
        collecting = [run for run in runs if run.started and not run.finished and run.pending == 0]
        if updating:
            _update_step(training, updating)
        if collecting:
            policy_actions = training.learner.act(_padded_obs(training, collecting))
            for run in collecting:
                with _member(run):
                    collected = _env_step(training, run, policy_actions[run.slot])
                if collected:
                    if run.num_timesteps > run.config["learning_starts"]:
                        _start_round(run)
                    else:
                        run.finished = run.num_timesteps >= run.member.spec.steps
        training.ticks += 1
        if on_progress is not None and training.ticks % report_every == 0:
            on_progress([run.num_timesteps for run in runs])
    if on_progress is not None:
        on_progress([run.num_timesteps for run in runs])
    training.wall_s = time.perf_counter() - start_time
    return training


def fit_population_dropping_diverged(members: Sequence[Member], device: str = "cpu",
                                     on_progress: Callable[[dict[int, int]], None] | None = None
                                     ) -> tuple[PopulationTraining | None, list[int], dict[int, str]]:
    """fit_population, leaving out the members that diverge and training the others again until
    a population finishes (a member's result does not depend on its batchmates). Returns the
    training (None if every member diverged), the indices into `members` of its members in slot
    order, and why each diverged member (by index) diverged."""
    diverged: dict[int, str] = {}
    while True:
        kept = [i for i in range(len(members)) if i not in diverged]
        if not kept:
            return None, [], diverged
        try:
            report = None if on_progress is None else \
                (lambda steps, kept=kept: on_progress(dict(zip(kept, steps))))
            return fit_population([members[i] for i in kept], device, report), kept, diverged
        except MemberDiverged as exc:
            diverged[kept[exc.slot]] = str(exc)


def member_model(training: PopulationTraining, k: int, device: str = "cpu"):
    """The member in slot k as an SB3 model of its spec and seed, holding its trained policy (the
    actor, critics and their targets; enough to score or save it)."""
    run = training.members[k]
    model = build_sb3_model(run.member.spec, run.member.seed, device)
    model.policy.load_state_dict(training.policy_state_dict(k))
    model.num_timesteps, model._episode_num = run.num_timesteps, run.episodes
    model._n_updates = int(training.learner.n_updates[k])
    model._current_progress_remaining = run.progress_remaining
    return model


def train_population_into(members: Sequence[Member], run_dirs: Sequence[str | Path], device: str = "cpu",
                          on_progress: Callable[[dict[int, int]], None] | None = None
                          ) -> tuple[PopulationTraining | None, dict[int, str]]:
    """fit_population_dropping_diverged, then each trained member into its run directory (given
    per member; each must not hold a run yet): its record, curve, model (its policy: actor,
    critics and their targets; not the optimiser state) and a status naming the population.
    Returns the training (None if every member diverged) and, per diverged member (index into
    `members`), why; a diverged member's directory is not written."""
    if len(run_dirs) != len(members):
        raise ValueError(f"{len(run_dirs)} run directories for {len(members)} members")
    runs = [RunDirectory(Path(path)) for path in run_dirs]
    for run in runs:
        run.check_writable()
        if run.exists():
            raise InputError(f"{run.path} already holds a training run")
    training, kept, diverged = fit_population_dropping_diverged(members, device, on_progress)
    if training is None:
        return None, diverged
    stats = training.stats()
    for slot, index in enumerate(kept):
        run, member, state = runs[index], members[index], training.members[slot]
        with run.lock():
            run.create(RunRecord.new(member.spec, seed=member.seed, torch_threads=torch.get_num_threads(),
                                     device=device))
            status = {"steps_done": state.num_timesteps, "finished": True, "episodes": state.episodes,
                      "wall_s": round(training.wall_s, 3),
                      "steps_per_s": round(state.num_timesteps / max(training.wall_s, 1e-9), 2),
                      "engine": "population", "population": stats}
            run.finish(member_model(training, slot, device), state.curves.frame(0), status)
    return training, diverged
