"""The drive benchmark's test cases; the reference set is fixed data.

The three test cases run the paper's 10 000-step test: 20 references from a state-space-coverage
design (DESSCA), 500 steps each, one continuous episode from zero. Every step is scored against
the reference active during that step. The HPO objective set ("hpo") is separate from them: seeded
episodes with one random training-distribution reference each, so studies do not tune on the test.
Each test case takes a `plant` option: vector (the default, the exact plant) or gem (the reference
simulator); the PI's metrics agree to ~1e-9 between them (envs.drive.plant).
"""
from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from envs.data import package_data
from envs.drive.env import DEFAULT_PLANT, DriveEnv, check_plant
from envs.drive.plant import check_references
from envs.errors import InputError
from envs.testcases import MAX_EPISODES, MAX_STEPS, BlockMetric, TestCase, check_count

TRACKED_AXES = ("i_d", "i_q")

TEST_SEED = 30_001           # the episodes are deterministic; the seed only keeps the interface uniform
HPO_SEED = 30_100            # episode j of the HPO objective set uses HPO_SEED + j
BLOCK_STEPS, STEADY_STATE_SKIP_STEPS = 500, 200
TEST_REFERENCES = 20         # the paper's test uses the first 20 of the authors' 50 DESSCA references
DESSCA_SEED = 30_002

# Our reference-change windows (the paper's windows are unknown): 20 steps before to 180
# after a change, i.e. the transient the steady-state metric skips. The largest, the median and
# the smallest of the 19 changes by the length of the reference jump.
REFERENCE_CHANGE_WINDOWS = {
    "change_large_at_8000": (8000 - 20, 8000 + 180),
    "change_medium_at_8500": (8500 - 20, 8500 + 180),
    "change_small_at_5500": (5500 - 20, 5500 + 180),
}


def stored_references() -> np.ndarray:
    """The stored set: (20, 2) normalised [i*_sd, i*_sq], the authors' DESSCA references."""
    frame = pd.read_csv(package_data("drive_test_references.csv"))
    return check_references(frame[["i_sd_ref", "i_sq_ref"]].to_numpy(dtype=float)[:TEST_REFERENCES])


def feasible_reference_density(x: np.ndarray) -> np.ndarray:
    """Uniform density on the half disc i_sd <= 0, i_sd^2 + i_sq^2 <= 1 (currents within the limit).

    `x` has shape (2, ...) = [i_sd, i_sq]; the stored references all lie in this region.
    """
    x = np.asarray(x, dtype=float)
    inside = (x[0] <= 0.0) & (x[0] ** 2 + x[1] ** 2 <= 1.0)
    return inside / (np.pi / 2.0)


def draw_references(n: int = TEST_REFERENCES, seed: int = DESSCA_SEED) -> np.ndarray:
    """A new (n, 2) reference set from DESSCA (Schenke and Wallscheid), reproducible from `seed`.

    Each reference is placed where the coverage of the ones before falls furthest below the
    feasible-region density. DESSCA's optimiser draws from numpy's global generator, so it is
    seeded here and restored afterwards.
    """
    if n < 1:
        raise InputError(f"number of references must be >= 1, got {n}")
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with pyswarms_logging_contained():
            from dessca import DesscaModel  # optional heavy import (kalepy, pyswarms)

            model = DesscaModel(box_constraints=[[-1.0, 0.0], [-1.0, 1.0]], reference_pdf=feasible_reference_density)
            references = []
            for _ in range(n):
                sample = model.sample_optimally()
                model.update_coverage_pdf(np.reshape(sample, (-1, 1)))
                references.append(sample)
    finally:
        np.random.set_state(saved)
    return check_references(np.array(references))


@contextlib.contextmanager
def pyswarms_logging_contained() -> Iterator[None]:
    """Undo what DESSCA's optimiser (pyswarms) does to logging on import and on every optimiser:
    it replaces the root logger's handlers with INFO to stderr and to ./report.log."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    report = Path.cwd() / "report.log"
    report_existed = report.exists()
    try:
        yield
    finally:
        for handler in root.handlers[:]:
            if handler not in handlers:
                root.removeHandler(handler)
                handler.close()
        for handler in handlers:
            if handler not in root.handlers:
                root.addHandler(handler)
        root.setLevel(level)
        if not report_existed:
            report.unlink(missing_ok=True)


def reference_test_env(references: np.ndarray, plant: str = DEFAULT_PLANT) -> DriveEnv:
    """One episode over `references` (each held BLOCK_STEPS) from zero, on `plant` (vector or gem).

    Observations are float64 here: the float32 rounding of the measurement alone would cost a
    controller ~1e-4 on the steady-state metric (25x the PI's control error); agents see float32
    either way through their feature wrapper.
    """
    return DriveEnv(episode_steps=len(references) * BLOCK_STEPS, random_references=False, references=references,
                    block_steps=BLOCK_STEPS, observation_dtype=np.float64, plant=check_plant(plant))


def _test_case(name: str, description: str, plant: str, **scoring) -> TestCase:
    references, plant = stored_references(), check_plant(plant)
    return TestCase(name, "drive", TRACKED_AXES, lambda: reference_test_env(references, plant), [TEST_SEED],
                    description=f"{description} ({plant} plant)", **scoring)


def references_test(plant: str = DEFAULT_PLANT) -> TestCase:
    return _test_case("references", "20 DESSCA references x 500 steps, one episode from zero, every step scored",
                      plant)


def steady_state(plant: str = DEFAULT_PLANT) -> TestCase:
    return _test_case("steady-state", "20 DESSCA references x 500 steps, one episode from zero, skip 200 per block",
                      plant, metric=BlockMetric(BLOCK_STEPS, STEADY_STATE_SKIP_STEPS))


def reference_changes(plant: str = DEFAULT_PLANT) -> TestCase:
    return _test_case("reference-changes", "the 20-reference episode with three reference-change windows",
                      plant, windows=REFERENCE_CHANGE_WINDOWS)


def hpo_objective(episodes: int = 20, episode_steps: int = 1000, plant: str = DEFAULT_PLANT) -> TestCase:
    episodes = check_count("episodes", episodes, 1, MAX_EPISODES)
    episode_steps = check_count("episode_steps", episode_steps, 1, MAX_STEPS)
    plant = check_plant(plant)
    return TestCase("hpo", "drive", TRACKED_AXES,
                    lambda: DriveEnv(episode_steps=episode_steps, random_references=True, observation_dtype=np.float64,
                                     plant=plant),
                    [HPO_SEED + j for j in range(episodes)],
                    description=f"{episodes} episodes x {episode_steps} steps, one random reference each "
                                f"(i*_sd ~ U(-1, 0), i*_sq ~ U(-1, 1)), from zero ({plant} plant)")
