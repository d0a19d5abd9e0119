"""Trials per core-hour of an agent study: the sb3 engine (one stable-baselines3 agent per trial
and seed) against the population engine (K trials as one population), side by side in one run.

The same study both ways: SEC-DDPG on the grid, the whole table searched (`search: all`) with the
networks fixed (actor 2 x 25, critic 2 x 64, as the equal-tuning studies fix them), N training
steps per trial, one seed per trial, the objective `hpo` at E x 1000 steps, the random sampler
(seeded: both engines draw the same trials in the same order). Each study runs in this process,
one torch thread; CPU seconds are this process's. The stored values are compared too (equal
within float32 round-off is what the engines promise; the run prints the largest difference).

    python -m bench.bench_population_study [--steps 20000] [--trials 8] [--population 8] [--episodes 20]
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import torch
import yaml

from bench.bench_batched import cpu_name
from hpo.execution import storage
from hpo.studies import engine as study_engine


def definition(folder: Path, engine: str, args) -> Path:
    data = {"benchmark": "grid", "method": "sec-ddpg", "engine": engine, "budget_steps": args.steps,
            "trials": args.trials, "workers": 1, "seed": 0, "search": "all",
            "fixed": {"actor_layers": 2, "actor_neurons": 25, "critic_layers": 2, "critic_neurons": 64},
            "sampler": {"name": "random"},
            "objective": {"test_case": "hpo", "options": {"episodes": args.episodes, "episode_steps": 1000},
                          "seeds_per_trial": 1}}
    if engine == "population":
        data["population"] = args.population
    path = folder / f"{engine}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run(folder: Path, engine: str, args) -> tuple[float, float, list]:
    url = f"sqlite:///{folder / 'bench.db'}"
    study_engine.launch(definition(folder, engine, args), name=engine, storage_url=url, create_only=True)
    wall, cpu = time.perf_counter(), time.process_time()
    study_engine.serve(url, engine)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    trials = sorted(storage.load_study(storage.open_storage(url), engine).trials, key=lambda t: t.number)
    return wall, cpu, trials


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_population_study",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="training steps per trial (N)")
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--population", type=int, default=8, help="trials per population (K)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes of the hpo objective (1000 steps)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{cpu_name()}, torch {torch.__version__}, 1 thread; grid SEC-DDPG, search all, N = {args.steps}, "
          f"{args.trials} trials x 1 seed, objective hpo {args.episodes} x 1000 steps")
    with tempfile.TemporaryDirectory() as folder:
        results = {engine: run(Path(folder), engine, args) for engine in ("sb3", "population")}
    for engine, (wall, cpu, trials) in results.items():
        done = sum(t.state.name == "COMPLETE" for t in trials)
        label = engine if engine == "sb3" else f"population K = {args.population}"
        print(f"  {label:<18} {cpu:8.1f} CPU s ({wall:.1f} s wall), {done} trials complete: "
              f"{3600 * len(trials) / cpu:8.1f} trials per core-hour")
    populations = {tuple(t.user_attrs.get("batch", [t.number])): t.user_attrs["population"]
                   for t in results["population"][2] if "population" in t.user_attrs}
    for numbers, stats in sorted(populations.items()):
        print(f"  population of trials {', '.join(map(str, numbers))}: {stats['update_calls']} updates, "
              f"fill {stats['fill']:.0%} of {stats['members']} members, row padding {stats['row_padding']:.0%}")
    ratio = results["sb3"][1] / results["population"][1]
    pairs = [(a.value, b.value) for a, b in zip(results["sb3"][2], results["population"][2])
             if a.value is not None and b.value is not None]
    worst = max((abs(a - b) / max(abs(a), 1e-12) for a, b in pairs if math.isfinite(a) and math.isfinite(b)),
                default=float("nan"))
    print(f"population / sb3: {ratio:.2f}x trials per core-hour; largest relative difference of a trial's "
          f"value {worst:.2e} over {len(pairs)} trials")


if __name__ == "__main__":
    main()
