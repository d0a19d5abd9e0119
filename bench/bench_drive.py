"""Drive env speed, gym-electric-motor (GEM) against the exact vector plant, side by side in one run:
`DriveEnv` steps/s on each plant, bare and SEC-wrapped (what training steps), the vector plant
batched over 64 envs (`VectorDriveEnv`), and how far the trajectories of GEM's two ODE solvers and
of the vector plant lie from GEM's default (dopri5) on the 10 000-step PI test.

    python -m bench.bench_drive [--steps N] [--envs K]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from bench._timing import env_steps_per_s
from envs.agent_env import wrap_for_agent
from envs.drive.cases import BLOCK_STEPS, stored_references
from envs.drive.env import DriveEnv
from envs.drive.pi import DrivePI
from envs.drive.vector import VectorDriveEnv
from hpo.agents.build import sec_config
from hpo.agents.schema import paper_config


def bare_env_steps_per_s(steps: int, plant: str) -> float:
    return env_steps_per_s(DriveEnv(episode_steps=1000, plant=plant), steps)


def wrapped_env_steps_per_s(steps: int, plant: str) -> float:
    env = wrap_for_agent(DriveEnv(episode_steps=1000, reward_gamma=0.946, plant=plant), past_measurements=5,
                         sec=sec_config(paper_config("drive", "sec-ddpg"), "sec-ddpg", total_steps=steps))
    return env_steps_per_s(env, steps)


def batched_env_steps_per_s(steps: int, n_envs: int) -> float:
    """Env steps/s (all envs counted) of `n_envs` vector-plant envs as one batch, under the random
    actions of `env_steps_per_s`, resetting at episode ends."""
    venv = VectorDriveEnv([DriveEnv(episode_steps=1000) for _ in range(n_envs)])
    venv.reset(seed=list(range(n_envs)))
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(steps, n_envs, 2)).astype(np.float32)
    start = time.perf_counter()
    for k in range(steps):
        _, _, _, truncated, _ = venv.step(actions[k])
        if truncated[0]:
            venv.reset()
    return steps * n_envs / (time.perf_counter() - start)


def pi_test_currents(plant: str, solver: str | None = None) -> np.ndarray:
    """i_dq [A] of the PI over the 20-reference test, (10 000, 2)."""
    references = stored_references()
    env = DriveEnv(episode_steps=len(references) * BLOCK_STEPS, random_references=False, references=references,
                   solver=solver, observation_dtype=np.float64, plant=plant)
    controller = DrivePI()
    obs, _ = env.reset(seed=0)
    currents = []
    for _ in range(env.episode_steps):
        obs, _, _, _, info = env.step(controller(obs))
        currents.append(info["i_dq"])
    return np.array(currents)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000, help="vector-plant steps per row (GEM: a tenth)")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3, help="the rows are measured in turn this often; "
                                                                 "each keeps its best (the least disturbed)")
    args = parser.parse_args(argv or [])
    gem_steps = max(args.steps // 10, 100)
    rows = {("DriveEnv", "gem (dopri5)", 1): lambda: bare_env_steps_per_s(gem_steps, "gem"),
            ("DriveEnv", "vector", 1): lambda: bare_env_steps_per_s(args.steps, "vector"),
            ("VectorDriveEnv", "vector", args.envs): lambda: batched_env_steps_per_s(args.steps // 10, args.envs),
            ("SEC-wrapped DriveEnv (xi = 5)", "gem (dopri5)", 1): lambda: wrapped_env_steps_per_s(gem_steps, "gem"),
            ("SEC-wrapped DriveEnv (xi = 5)", "vector", 1): lambda: wrapped_env_steps_per_s(args.steps, "vector")}
    best = dict.fromkeys(rows, 0.0)
    for _ in range(args.repeats):
        for row, measure in rows.items():
            best[row] = max(best[row], measure())
    gem = {False: best["DriveEnv", "gem (dopri5)", 1], True: best["SEC-wrapped DriveEnv (xi = 5)", "gem (dopri5)", 1]}
    print(f"best of {args.repeats}, measured in turn\n"
          "| env | plant | envs | env steps/s | x GEM |\n|---|---|---|---|---|")
    for (env, plant, envs), rate in best.items():
        print(f"| {env} | {plant} | {envs} | {rate:,.0f} | {rate / gem[env.startswith('SEC')]:,.1f} |")
    reference = pi_test_currents("gem")
    for label, currents in (("GEM euler", pi_test_currents("gem", "euler")), ("vector", pi_test_currents("vector"))):
        deviation = np.abs(currents - reference)
        print(f"PI 10 000-step test, {label} vs GEM dopri5: max |delta i_dq| {deviation.max():.3g} A, "
              f"rms {np.sqrt((deviation**2).mean()):.3g} A")


if __name__ == "__main__":
    import sys
    main(sys.argv[1:])
