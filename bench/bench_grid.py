"""Grid env speed: SEC-wrapped single env (what training steps) and the bare plant batched."""
from __future__ import annotations

import argparse
import time

import numpy as np

from bench._timing import env_steps_per_s
from envs.agent_env import make_agent_env
from envs.grid.plant import GridPlant
from hpo.agents.build import sec_config
from hpo.agents.schema import paper_config


def wrapped_env_steps_per_s(steps: int) -> float:
    env = make_agent_env("grid", episode_steps=1000, past_measurements=5,
                         sec=sec_config(paper_config("grid", "sec-ddpg"), "sec-ddpg", total_steps=steps),
                         reward_gamma=0.946)
    return env_steps_per_s(env, steps)


def batched_plant_env_steps_per_s(steps: int, n_envs: int) -> float:
    rng = np.random.default_rng(0)
    plant = GridPlant(batch_shape=(n_envs,))
    plant.reset()
    m_abc = rng.uniform(-1, 1, size=(n_envs, 3))
    r_load = rng.uniform(14, 200, size=(n_envs, 1))   # one load per env, every step a new one
    start = time.perf_counter()
    for _ in range(steps):
        plant.step(m_abc, r_load)
    return steps * n_envs / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--envs", type=int, default=64)
    args = parser.parse_args(argv or [])
    print(f"SEC-wrapped grid env (xi = 5), single env: {wrapped_env_steps_per_s(args.steps):,.0f} env steps/s")
    print(f"bare GridPlant batched over {args.envs} envs (per-env loads): "
          f"{batched_plant_env_steps_per_s(args.steps // 5, args.envs):,.0f} env steps/s")


if __name__ == "__main__":
    import sys
    main(sys.argv[1:])
