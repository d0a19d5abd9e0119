"""Drive env speed per GEM ODE solver (SEC-wrapped single env, what training steps) and how far
the solvers' trajectories differ on the 10 000-step PI test (the measurement behind the default)."""
from __future__ import annotations

import argparse

import numpy as np

from envs.agent_env import wrap_for_agent
from envs.drive.cases import BLOCK_STEPS, stored_references
from envs.drive.env import SOLVERS, DriveEnv
from envs.drive.pi import DrivePI
from hpo.agents import sec_config
from hpo.schema import paper_config

from bench._timing import env_steps_per_s


def wrapped_env_steps_per_s(steps: int, solver: str) -> float:
    env = wrap_for_agent(DriveEnv(episode_steps=1000, reward_gamma=0.946, solver=solver),
                         past_measurements=5, sec=sec_config(paper_config("drive", "sec-ddpg"), "sec-ddpg", total_steps=steps))
    return env_steps_per_s(env, steps)


def pi_test_currents(solver: str) -> np.ndarray:
    """i_dq [A] of the PI over the 20-reference test, (10 000, 2)."""
    references = stored_references()
    env = DriveEnv(episode_steps=len(references) * BLOCK_STEPS, random_references=False, references=references,
                   solver=solver, observation_dtype=np.float64)
    controller = DrivePI()
    obs, _ = env.reset(seed=0)
    currents = []
    for _ in range(env.episode_steps):
        obs, _, _, _, info = env.step(controller(obs))
        currents.append(info["i_dq"])
    return np.array(currents)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args(argv or [])
    for solver in SOLVERS:
        print(f"SEC-wrapped drive env (xi = 5), solver {solver}: "
              f"{wrapped_env_steps_per_s(args.steps, solver):,.0f} env steps/s")
    reference, other = (pi_test_currents(solver) for solver in SOLVERS)
    deviation = np.abs(other - reference)
    print(f"PI 10 000-step test, {SOLVERS[1]} vs {SOLVERS[0]}: max |delta i_dq| {deviation.max():.3g} A, "
          f"rms {np.sqrt((deviation**2).mean()):.3g} A")


if __name__ == "__main__":
    import sys
    main(sys.argv[1:])
