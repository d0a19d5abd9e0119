"""CPU seconds of one seed sweep (SEC-DDPG and DDPG, S seeds each) on the batched engine (the
seeds of one method as one batch) against the population engine (every cell, both methods, as
one population), side by side in one run, each sweep served in this process on one torch thread.

The configuration is studies/runs/small_<benchmark>_sec.yaml (the paper's with a 2 x 64 critic) at
N training steps; every cell is scored on the steady-state test case. Both engines promise the
same agents within float32 round-off, which training amplifies: at a few hundred steps the cells
agree to about 1e-4, at thousands only in distribution over seeds (the run prints both).

    python -m bench.bench_population_sweep [--benchmark grid] [--steps 5000] [--seeds 8]
"""
from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path

import torch

from bench.bench_batched import cpu_name
from hpo.common.experiments import experiment_file
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps import results as sweep_results


def run(folder: Path, engine: str, args) -> tuple[float, float, dict]:
    url = f"sqlite:///{folder / 'bench.db'}"
    source = str(experiment_file("runs", f"small_{args.benchmark}_sec.yaml"))
    sweep_engine.run(source=source, methods=["sec-ddpg", "ddpg"], seeds=f"0-{args.seeds - 1}", steps=args.steps,
                     name=engine, test_cases=["steady-state"],
                     storage_url=url, root=folder / engine, progress=False, create_only=True, engine=engine,
                     batch_size=2 * args.seeds if engine == "population" else args.seeds)
    wall, cpu = time.perf_counter(), time.process_time()
    sweep_engine.serve(engine, storage_url=url)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    cells = sweep_results.results(engine, storage_url=url).cells
    values = {(row["method"], row["seed"]): row["steady-state:mean_reward"] for _, row in cells.iterrows()
              if row["state"] == "done"}
    return wall, cpu, values


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_population_sweep", description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", choices=["grid", "drive"], default="grid")
    parser.add_argument("--steps", type=int, default=5000, help="training steps per cell (N)")
    parser.add_argument("--seeds", type=int, default=8, help="seeds per method (S)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{cpu_name()}, torch {torch.__version__}, 1 thread; {args.benchmark} small configuration, "
          f"N = {args.steps}, 2 methods x {args.seeds} seeds, scored on steady-state")
    with tempfile.TemporaryDirectory() as folder:
        results = {engine: run(Path(folder), engine, args) for engine in ("batched", "population")}
    for engine, (wall, cpu, values) in results.items():
        label = f"batched K = {args.seeds}" if engine == "batched" else f"population K = {2 * args.seeds}"
        print(f"  {label:<18} {cpu:8.1f} CPU s ({wall:.1f} s wall), {len(values)} cells done")
    (_, batched_cpu, batched), (_, population_cpu, population) = results["batched"], results["population"]
    worst = max((abs(batched[k] - population[k]) / max(abs(batched[k]), 1e-12) for k in batched.keys() & population
                 if math.isfinite(batched[k]) and math.isfinite(population[k])), default=float("nan"))
    for method in ("sec-ddpg", "ddpg"):
        medians = [statistics.median(v for (m, _), v in values.items() if m == method)
                   for values in (batched, population)]
        print(f"  {method}: median steady-state reward batched {medians[0]:.4f}, population {medians[1]:.4f}")
    print(f"population / batched: {batched_cpu / population_cpu:.2f}x cells per core-hour; largest relative "
          f"difference of a cell's value {worst:.2e} (float32 round-off, which training amplifies: it grows with N)")


if __name__ == "__main__":
    main()
