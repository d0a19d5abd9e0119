"""Test cases: fixed, seeded episodes that score any controller (docs/evaluation.md).

A controller is a callable from the observation of the env it sees to an action, with an
optional `reset()` (called at every episode start) and an optional `wrap_env(env) -> env`
(an agent's feature/SEC stack), or a stable-baselines3 model trained on the bare plant env
(its deterministic `predict` is used). Every controller run on a test case sees the same seeds, so
the same loads, references and measurement noise.

Metrics are mean per-step task rewards with gamma = 0 and no SEC penalties, read from
`info["reward_task"]` (on measured signals) and `info["reward_noise_free"]` (true signals), and
control metrics (RMS error, offset per axis) from the true `info["tracking_error"]` in physical
units, over the same scored steps. The test cases themselves live in the benchmark packages.
"""
from __future__ import annotations

import array
import csv
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence, TextIO

import gymnasium as gym
import numpy as np
import pandas as pd
from tqdm import tqdm

from envs.errors import InputError

# bounds of the count options of test cases (episodes, episode_steps, steps)
MAX_EPISODES = 100_000
MAX_STEPS = 100_000_000          # 10 000 s of plant time at ts = 1e-4 s


def check_count(name: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    """A count (a test-case option, a study file's integer) as an int in [minimum, maximum]
    (no upper bound where `maximum` is None); InputError naming it otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum \
            or (maximum is not None and value > maximum):
        bound = f"in [{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
        raise InputError(f"{name} = {value!r} must be an integer {bound}")
    return int(value)


class ScoredBlocks:
    """A metric: the mean over scored blocks of the mean per-step reward in each block."""

    def blocks(self, steps: int) -> list[slice]:
        raise NotImplementedError

    def block_means(self, rewards: np.ndarray) -> np.ndarray:
        """The mean per-step reward of each scored block of one episode (the metric is their mean)."""
        return np.array([rewards[block].mean() for block in self.blocks(len(rewards))])

    def __call__(self, rewards: np.ndarray) -> float:
        return float(np.mean(self.block_means(rewards)))


@dataclass(frozen=True)
class EpisodeMetric(ScoredBlocks):
    """Mean over the whole episode (one block, every step scored)."""

    def blocks(self, steps: int) -> list[slice]:
        return [slice(0, steps)]


@dataclass(frozen=True)
class BlockMetric(ScoredBlocks):
    """Steady-state metric: mean over blocks j of mean(r[block j][skip:])."""

    block_steps: int
    skip_steps: int

    def blocks(self, steps: int) -> list[slice]:
        return [slice(j * self.block_steps + self.skip_steps, (j + 1) * self.block_steps)
                for j in range(steps // self.block_steps)]


def control_metrics(errors: Sequence[np.ndarray], metric: ScoredBlocks,
                    axes: Sequence[str]) -> tuple[float, dict[str, float]]:
    """RMS of the true tracking error over the scored steps and all axes, and the offset per axis:
    the mean over blocks (of all episodes) of |mean error in the block|. `errors`: per episode
    (steps, axes) in physical units."""
    blocks = [episode[block] for episode in errors for block in metric.blocks(len(episode))]
    rms = float(np.sqrt(np.mean(np.concatenate(blocks) ** 2)))
    offsets = np.mean([np.abs(block.mean(axis=0)) for block in blocks], axis=0)
    return rms, dict(zip(axes, map(float, offsets)))


@dataclass
class TestResult:
    test_case: str
    mean_reward: float                  # the paper's metric on measured signals
    mean_reward_noise_free: float       # the same metric on the true signals: the control error
    rms_error: float                    # RMS true tracking error y* - y [V or A], scored steps, all axes
    offset: dict[str, float]            # per axis: mean over blocks of |mean true error| [V or A]
    steps: int = 0                      # env steps the test case ran (all episodes)
    window_rewards: dict[str, float] = field(default_factory=dict)
    trace: pd.DataFrame | None = None
    # False where the plant measures exactly: mean_reward_noise_free then repeats mean_reward, and
    # the summary, the printed tables and the trace leave it out
    measurement_noise: bool = True

    def summary(self) -> dict[str, Any]:
        out = {"test_case": self.test_case, "mean_reward": self.mean_reward}
        if self.measurement_noise:
            out["mean_reward_noise_free"] = self.mean_reward_noise_free
        out["rms_error"] = self.rms_error
        out.update({f"offset_{axis}": value for axis, value in self.offset.items()})
        out.update({f"window_{name}": value for name, value in self.window_rewards.items()})
        return out


class TraceFrame:
    """Trace rows kept in memory; `close()` gives them as a DataFrame (short test cases, tests)."""

    def __init__(self):
        self.rows: list[dict[str, float]] = []

    def add(self, row: dict[str, float]) -> None:
        self.rows.append(row)

    def close(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


class TraceCsv:
    """Trace rows streamed to the CSV `file`, `chunk_rows` at a time, so memory does not grow with
    the episode (a 10-million-step profile would need ~30 GB as a DataFrame). The file equals what
    `TraceFrame`'s DataFrame gives with `to_csv(index=False)`."""

    def __init__(self, file: TextIO, chunk_rows: int = 10_000):
        self.file, self.chunk_rows = file, chunk_rows
        self.rows: list[dict[str, float]] = []
        self.writer: csv.DictWriter | None = None

    def add(self, row: dict[str, float]) -> None:
        self.rows.append(row)
        if len(self.rows) >= self.chunk_rows:
            self.flush()

    def flush(self) -> None:
        if self.writer is None:
            self.writer = csv.DictWriter(self.file, fieldnames=list(self.rows[0]), lineterminator="\n")
            self.writer.writeheader()
        self.writer.writerows(self.rows)
        self.rows.clear()
        self.file.flush()

    def close(self) -> None:
        if self.rows:
            self.flush()


@dataclass
class TestCase:
    """Episodes of a plant env, one per seed, all scored with `metric`.

    `make_env()` builds the bare plant env (gamma 0, the test's load/references, fixed length).
    `tracked_axes` names the axes of the env's `info["tracking_error"]` (the benchmark's tracked
    signals). `windows` name step ranges [start, stop) of the first episode scored separately
    (load-step and reference-change windows for the qualitative figures).
    """

    name: str
    benchmark: str
    tracked_axes: tuple[str, ...]
    make_env: Callable[[], gym.Env]
    episode_seeds: Sequence[int]
    metric: ScoredBlocks = EpisodeMetric()
    windows: dict[str, tuple[int, int]] = field(default_factory=dict)
    description: str = ""

    def run(self, controller: Callable, trace: bool | TraceCsv = False, progress: bool = False) -> TestResult:
        """Score `controller`. `trace`: True keeps the time series in `result.trace` (a DataFrame),
        a `TraceCsv` streams it to its file. `progress`: a progress bar over the steps, shown only
        when stderr is a terminal."""
        if hasattr(controller, "predict") and not callable(controller):
            model = controller
            controller = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
        env = self.make_env()
        plant = env.unwrapped
        wrap = getattr(controller, "wrap_env", None)
        if wrap is not None:
            env = wrap(env)
        reset = getattr(controller, "reset", None)
        sink = TraceFrame() if trace is True else trace or None
        # flat float buffers: 40 bytes per step for the metrics, not a Python object per value
        rewards, noise_free, errors, lengths = array.array("d"), array.array("d"), array.array("d"), []
        bar = tqdm(total=len(self.episode_seeds) * plant.episode_steps, desc=f"{self.benchmark} {self.name}",
                   unit="step", disable=None if progress else True, mininterval=0.5)
        for episode, seed in enumerate(self.episode_seeds):
            obs, info = env.reset(seed=int(seed))
            if reset is not None:
                reset()
            step, done = 0, False
            while not done:
                action = np.asarray(controller(obs), dtype=float)
                if not np.all(np.isfinite(action)):
                    raise FloatingPointError(f"{self.name}: controller returned a non-finite action {action}")
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                step += 1
                rewards.append(info["reward_task"])
                noise_free.append(info["reward_noise_free"])
                errors.extend(np.asarray(info["tracking_error"], dtype=float).tolist())
                if sink is not None:
                    if not plant.has_measurement_noise:
                        info = {key: value for key, value in info.items() if key != "reward_noise_free"}
                    sink.add(flatten_signals(info, episode=episode, step=step, time_s=step * plant.ts_s,
                                             action=action))
                bar.update()
            lengths.append(step)
        bar.close()
        frame = sink.close() if sink is not None else None
        rewards, noise_free = np.frombuffer(rewards), np.frombuffer(noise_free)
        return self.result(rewards, noise_free, np.frombuffer(errors).reshape(len(rewards), -1), lengths,
                           measurement_noise=bool(plant.has_measurement_noise),
                           trace=frame if trace is True else None)

    def result(self, rewards: np.ndarray, noise_free: np.ndarray, errors: np.ndarray, lengths: Sequence[int], *,
               measurement_noise: bool, trace: pd.DataFrame | None = None) -> TestResult:
        """The metrics of the test case's episodes, laid out one after another: `rewards` and
        `noise_free` (steps,), `errors` (steps, axes), `lengths` the episodes' steps. (`run`'s
        last part; a batched rollout that lays its episodes out alike gets the same floats.)"""
        bounds = np.cumsum([0, *lengths])
        per_episode = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        rewards, noise_free = np.ascontiguousarray(rewards, dtype=float), np.ascontiguousarray(noise_free, dtype=float)
        errors = np.ascontiguousarray(errors, dtype=float)
        windows = {name: float(rewards[per_episode[0]][a:b].mean()) for name, (a, b) in self.windows.items()}
        rms_error, offset = control_metrics([errors[e] for e in per_episode], self.metric, self.tracked_axes)
        return TestResult(
            test_case=self.name,
            mean_reward=float(np.mean([self.metric(rewards[e]) for e in per_episode])),
            mean_reward_noise_free=float(np.mean([self.metric(noise_free[e]) for e in per_episode])),
            rms_error=rms_error,
            offset=offset,
            steps=len(rewards),
            window_rewards=windows,
            trace=trace,
            measurement_noise=measurement_noise,
        )


_FRAME_LABELS = {"_dq0": "dq0", "_abc": "abc", "_dq": "dq"}


def flatten_signals(info: dict, **extra: Any) -> dict[str, float]:
    """One trace row: integers as they are, other scalars as floats, vectors as one column per component.

    A vector named *_dq0, *_abc or *_dq gets the component letters (v_dq0 -> v_d, v_q, v_0);
    others get an index (action -> action_0, action_1, ...).
    """
    row: dict[str, float] = {}
    for key, value in {**extra, **info}.items():
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            row[key] = int(value)   # counters (episode, step) stay integers in the CSV
            continue
        values = np.asarray(value, dtype=float)
        if values.ndim == 0:
            row[key] = float(values)
            continue
        labels = [str(j) for j in range(values.size)]
        stem = key
        for suffix, letters in _FRAME_LABELS.items():
            if key.endswith(suffix) and values.size == len(letters):
                stem, labels = key[: -len(suffix)], list(letters)
                break
        for label, component in zip(labels, values.ravel()):
            row[f"{stem}_{label}"] = float(component)
    return row

