"""One Markdown table of the project's speeds, every row measured in this run on this machine:
env steps/s (grid plant bare, SEC-wrapped and batched; drive SEC-wrapped on both plants and
batched), training env steps/s
(SEC-DDPG and DDPG, the paper's networks and a small one), a gradient step's FLOP/s against the
same matmuls, sweep cells per hour (1 and 2 workers, local and dask executors, a fixed tiny
budget) and the study engine's overhead per trial on SQLite and PostgreSQL (a throwaway server,
tests/postgres_server.py, where none is given).

    python -m bench.bench_table [--quick] [--postgres URL]
"""
from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import optuna
import torch
import yaml

from bench import bench_drive, bench_grid, bench_orchestration, bench_training
from bench._timing import env_steps_per_s

# the tiny cells of tests/test_sweeps.py: the table measures the sweep machinery, not training
TINY_CELL = {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16, "batch_size": 16,
             "train_freq": 50, "episode_steps": 150, "learning_starts": 50}
SIZES = {  # full, --quick
    "env_steps": (50_000, 5_000), "train_steps": (6000, 1000), "chunk": (500, 250), "paper_train_steps": (2000, 500),
    "grad_steps": (100, 20), "sweep_seeds": (4, 2), "sweep_steps": (1000, 300), "study_trials": (40, 10)}


def grid_bare_env_steps_per_s(steps: int) -> float:
    from envs.registry import get_benchmark
    return env_steps_per_s(get_benchmark("grid").make_plant_env(episode_steps=1000), steps)


def training_rate(steps: int, chunk: int, nets: dict) -> dict[str, float]:
    """Env steps per CPU second while training (median over chunks after the warm-up one)."""
    seconds = bench_training.paired_training_chunks(steps, chunk, {**nets, "learning_starts": chunk})
    return {method: chunk / statistics.median(values[1:]) for method, values in seconds.items()}


def sweep_cells_per_hour(seeds: int, steps: int, workers: int, executor: str, folder: Path) -> float:
    """Cells per hour of a sweep of 2 methods x `seeds` tiny cells (wall time of `sweep run`)."""
    from hpo.sweeps.engine import engine as sweep_engine

    folder.mkdir(parents=True, exist_ok=True)
    run_file = folder / "tiny.yaml"
    run_file.write_text(yaml.safe_dump({"benchmark": "grid", "method": "sec-ddpg", "steps": steps,
                                        "config": TINY_CELL}))
    name = f"{executor}{workers}"
    start = time.perf_counter()
    with bench_orchestration._quiet():
        sweep_engine.run(source=str(run_file), methods=["sec-ddpg", "ddpg"], seeds=f"0-{seeds - 1}", workers=workers,
                   name=name, test_cases=["steady-state"], storage_url=f"sqlite:///{folder / 'sweeps.db'}",
                   root=folder / name, progress=False, executor=executor)
    return 2 * seeds / (time.perf_counter() - start) * 3600


def study_overhead_ms(trials: int, folder: Path, url: str | None) -> float:
    """Engine time per trial (in-trial storage + between trials) of the near-empty PI study."""
    options = next(iter(bench_orchestration.CASES.values()))
    folder.mkdir(parents=True, exist_ok=True)
    with bench_orchestration._quiet():
        r = bench_orchestration.measure(options, trials, 2, folder, url)
    return (r["in_trial_s"] + r["between_s"]) * 1e3


def postgres_url(given: str | None):
    """(url, server to stop) — the given URL, else a throwaway server's; (None, None) where there is none."""
    if given:
        return given, None
    try:
        from tests.postgres_server import PostgresServer, Unavailable
    except ImportError:
        return None, None
    try:
        server = PostgresServer.start()
    except Unavailable as exc:
        print(f"(no PostgreSQL row: {exc})")
        return None, None
    return server.create_database("bench"), server


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_table", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes: a few minutes")
    parser.add_argument("--postgres", metavar="URL", help="PostgreSQL database for the study row "
                                                          "(default: a throwaway server)")
    args = parser.parse_args(argv)
    n = {key: value[args.quick] for key, value in SIZES.items()}
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rows: list[tuple[str, str, str]] = []

    def row(what: str, value: float, unit: str, fmt: str = ",.0f") -> None:
        rows.append((what, format(value, fmt), unit))
        print(f"  {what}: {value:{fmt}} {unit}", flush=True)

    row("grid plant env, bare (1 env)", grid_bare_env_steps_per_s(n["env_steps"]), "env steps/s")
    row("grid env, SEC-wrapped (1 env)", bench_grid.wrapped_env_steps_per_s(n["env_steps"]), "env steps/s")
    row("grid plant, batched over 64 envs", bench_grid.batched_plant_env_steps_per_s(n["env_steps"] // 5, 64),
        "env steps/s")
    for plant in ("gem", "vector"):
        row(f"drive env, SEC-wrapped (1 env, {plant} plant)",
            bench_drive.wrapped_env_steps_per_s(n["env_steps"] // (50 if plant == "gem" else 5), plant), "env steps/s")
    row("drive env (vector plant), batched over 64 envs", bench_drive.batched_env_steps_per_s(n["env_steps"] // 50, 64),
        "env steps/s")
    for label, nets, steps in (("paper's networks (actor 2x25, critic 4x295)", {}, n["paper_train_steps"]),
                               ("small networks (critic 2x64)", bench_training.SMALL_NETS, n["train_steps"])):
        for method, rate in training_rate(steps, n["chunk"], nets).items():
            row(f"training {method}, {label}", rate, "env steps per CPU s", ",.1f")
    g = bench_training.gradient_step_flops(n["grad_steps"])
    row("gradient step, paper's networks (batch 261)", g["step_flops_per_s"] / 1e9, "GFLOP/s", ".2f")
    row("the same matmuls back to back", g["matmul_flops_per_s"] / 1e9, "GFLOP/s", ".2f")
    with tempfile.TemporaryDirectory() as folder:
        for executor in ("local", "dask"):
            for workers in (1, 2):
                cells = sweep_cells_per_hour(n["sweep_seeds"], n["sweep_steps"], workers, executor,
                                             Path(folder) / f"{executor}{workers}")
                row(f"sweep, {executor} executor, {workers} worker{'s' * (workers > 1)} "
                    f"({2 * n['sweep_seeds']} cells of {n['sweep_steps']} steps)", cells, "cells/h")
        url, server = postgres_url(args.postgres)
        try:
            for storage_name, storage_url in {"SQLite": None, **({"PostgreSQL": url} if url else {})}.items():
                row(f"study engine overhead per trial, {storage_name}, 2 workers",
                    study_overhead_ms(n["study_trials"], Path(folder) / storage_name, storage_url), "ms", ".1f")
        finally:
            if server is not None:
                server.stop()
                server.remove()
    print(f"\n{platform.node()}: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{'--quick' if args.quick else 'full sizes'}\n")
    print("| measurement | value | unit |\n|---|---:|---|")
    for what, value, unit in rows:
        print(f"| {what} | {value} | {unit} |")


if __name__ == "__main__":
    main()
