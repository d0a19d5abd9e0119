"""Scoring speed: a test case of several episodes one after another (TestCase.run, the reference)
against the same episodes as one batch (hpo.agents.batched.evaluation), side by side in one run.

CPU seconds (one torch thread) of scoring one SEC-DDPG agent (the paper's actor 2 x 25, a few
hundred training steps: the weights do not change the cost) on each benchmark's HPO objective, at
the study files' size (grid 10 x 1000 steps, drive 20 x 1000) and at --episodes; both paths give
the same floats (tests/test_batched.py), and the run checks that too. Then a sweep batch's K
agents (--agents) on each benchmark's steady-state case (one 10 000-step episode): one agent after
another against all K as one batch (hpo.agents.evaluation.evaluate_models, what a batched sweep's
cells are scored with).

    python -m bench.bench_scoring [--episodes 100] [--agents 8]
"""
from __future__ import annotations

import argparse
import time

import torch

from bench.bench_batched import cpu_name
from envs.registry import get_test_case
from hpo.agents import evaluation, schema
from hpo.agents.batched import evaluation as batched_evaluation
from hpo.agents.batched import training as batched_training


def agent(benchmark: str):
    spec = schema.RunSpec(benchmark, "sec-ddpg", "ddpg", 200, {"critic_layers": 2, "critic_neurons": 64,
                                                               "learning_starts": 100})
    return batched_training.to_sb3_model(batched_training.fit_batched(spec, [0]), 0), spec


def cpu_seconds(function) -> tuple[float, object]:
    start = time.process_time()
    result = function()
    return time.process_time() - start, result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_scoring", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="the larger objective's episodes (1000 steps)")
    parser.add_argument("--agents", type=int, default=8, help="a sweep batch's agents scored together")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"scoring one agent, 1 torch thread, {cpu_name()}; CPU s, one after another vs one batch")
    for benchmark, small in (("grid", 10), ("drive", 20)):
        model, spec = agent(benchmark)
        for episodes in (small, args.episodes):
            case = get_test_case(benchmark, "hpo", episodes=episodes, episode_steps=1000)
            sequential_s, sequential = cpu_seconds(lambda: case.run(evaluation.AgentController(model, spec)))
            batched_s, batched = cpu_seconds(lambda: batched_evaluation.evaluate_batched(model, spec, case))
            same = "same floats" if batched.summary() == sequential.summary() else "DIFFERENT"
            print(f"  {benchmark:<5} hpo {episodes:>4} x 1000 steps: {sequential_s:7.2f} s vs {batched_s:6.2f} s "
                  f"({sequential_s / batched_s:4.1f}x, {same})", flush=True)
    print(f"a sweep batch of {args.agents} agents on steady-state (one 10 000-step episode each); CPU s, "
          "one agent after another vs one batch")
    for benchmark in ("grid", "drive"):
        model, spec = agent(benchmark)
        case, models = get_test_case(benchmark, "steady-state"), [model] * args.agents
        sequential_s, sequential = cpu_seconds(lambda: [evaluation.evaluate_model(m, spec, case) for m in models])
        batched_s, batched = cpu_seconds(lambda: evaluation.evaluate_models(models, spec, case))
        same = "same floats" if [r.summary() for r in batched] == [r.summary() for r in sequential] else "DIFFERENT"
        print(f"  {benchmark:<5} steady-state x {args.agents}: {sequential_s:7.2f} s vs {batched_s:6.2f} s "
              f"({sequential_s / batched_s:4.1f}x, {same})", flush=True)


if __name__ == "__main__":
    main()
