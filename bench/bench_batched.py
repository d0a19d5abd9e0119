"""Training speed of the batched multi-seed engine (hpo.agents.batched) against stable-baselines3.

Env steps per CPU second (one torch thread, one process, so per core) of SEC-DDPG training with
the paper's configuration (actor 2 x 25, batch 261, train_freq 2 with one gradient step per env
step), for the critic 2 x 64 and the paper's 4 x 295: SB3 (one agent) and the engine with K
agents (K x its env steps). Each rate is the CPU time of `--steps` more steps after a warm-up
past learning_starts (the difference of two runs for the engine), so model building and the
random warm-up are left out (and a process's one-time start-up costs: one untimed run of each
comes first); SB3 and the engine take turns for `--rounds` rounds and each rate
is the median over them (a shared machine's slow spells then hit all alike). For 4 x 295 also the engine's FLOP/s
in its gradient steps against
the FLOP/s of a large matrix multiply on this core (the matmul peak it could reach).

    python -m bench.bench_batched [--benchmark grid|drive] [--ks 1 8 32] [--steps 400] [--big-steps 60] [--rounds 2]

The drive (`--benchmark drive`) trains on its exact vector plant in both (SB3 one DriveEnv, the
engine one VectorDriveEnv of K envs).
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from hpo.agents import build, schema
from hpo.agents.batched import learner as batched_learner
from hpo.agents.batched import training as batched_training
from hpo.agents.callbacks import DivergenceGuard, SecSchedule, find_sec_wrapper

WARMUP = 150   # env steps: past learning_starts (100), so updates run in every timed step
CRITICS = {"2x64": (2, 64), "4x295": (4, 295)}
BENCHMARK = {"name": "grid"}   # set by --benchmark


def run_spec(critic: tuple[int, int], steps: int) -> schema.RunSpec:
    layers, neurons = critic
    return schema.RunSpec(BENCHMARK["name"], "sec-ddpg", "ddpg", steps,
                          {"critic_layers": layers, "critic_neurons": neurons})


def sb3_rate(critic: tuple[int, int], steps: int) -> float:
    spec = run_spec(critic, WARMUP + steps)
    env = DivergenceGuard(build.make_training_env(spec.benchmark, spec.config, spec.method, spec.steps))
    model = build.build_model(spec.config, env, algo="ddpg", seed=0, total_steps=spec.steps)
    schedule = SecSchedule(find_sec_wrapper(env))
    model.learn(WARMUP, callback=schedule)
    start = time.process_time()
    model.learn(steps, callback=schedule, reset_num_timesteps=False)
    return steps / (time.process_time() - start)


def engine_rate(critic: tuple[int, int], k: int, steps: int) -> float:
    seconds = []
    for total in (WARMUP, WARMUP + steps):
        start = time.process_time()
        batched_training.fit_batched(run_spec(critic, total), list(range(k)))
        seconds.append(time.process_time() - start)
    return k * steps / (seconds[1] - seconds[0])


def matmul_share(k: int, reps: int = 5) -> tuple[float, float]:
    """(GFLOP/s of the engine's gradient step with the paper's networks, GFLOP/s of a 1024^3 sgemm)."""
    spec = run_spec(CRITICS["4x295"], 10_000)
    learner = batched_learner.BatchedTD3([batched_training.build_sb3_model(spec, s, "cpu") for s in range(k)],
                                         spec.config)
    batch, obs_dim, action_dim = spec.config["batch_size"], learner.actor.in_features, learner.actor.out_features
    obs, next_obs = torch.randn(k, batch, obs_dim), torch.randn(k, batch, obs_dim)
    actions = torch.rand(k, batch, action_dim) * 2 - 1
    data = (obs, actions, next_obs, torch.zeros(k, batch, 1), torch.randn(k, batch, 1) * 0.01)
    learner.update(*data)
    with FlopCounterMode(display=False) as counter:
        learner.update(*data)
    start = time.process_time()
    for _ in range(reps):
        learner.update(*data)
    step_flops_per_s = counter.get_total_flops() * reps / (time.process_time() - start)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    torch.mm(a, b)
    start = time.process_time()
    for _ in range(10):
        torch.mm(a, b)
    peak = 2 * 1024 ** 3 * 10 / (time.process_time() - start)
    return step_flops_per_s / 1e9, peak / 1e9


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_batched", description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", choices=("grid", "drive"), default="grid", help="the benchmark trained")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 8, 32], help="batch sizes K of the engine")
    parser.add_argument("--steps", type=int, default=400, help="timed env steps per agent, critic 2x64")
    parser.add_argument("--big-steps", type=int, default=60, help="timed env steps per agent, critic 4x295")
    parser.add_argument("--rounds", type=int, default=2, help="turns of SB3 and the engine; rates are medians")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    BENCHMARK["name"] = args.benchmark
    print(f"SEC-DDPG training on the {args.benchmark}, paper config, 1 torch thread, {cpu_name()}, "
          f"torch {torch.__version__}; env steps per CPU second (K agents: K x steps)")
    print(f"  {'critic':<7} {'SB3':>8} " + " ".join(f"{f'K={k}':>16}" for k in args.ks))
    for name, critic in CRITICS.items():
        steps = args.steps if name == "2x64" else args.big_steps
        rates: dict[object, list[float]] = {"sb3": [], **{k: [] for k in args.ks}}
        # a process's first training pays one-time costs (lazy imports and initialisation) that
        # would inflate the subtracted warm-up run and so the rate: one untimed run of each first
        sb3_rate(critic, 10)
        engine_rate(critic, 1, 10)
        for _ in range(args.rounds):
            rates["sb3"].append(sb3_rate(critic, steps))
            for k in args.ks:
                rates[k].append(engine_rate(critic, k, steps))
        reference = statistics.median(rates["sb3"])
        cells = []
        for k in args.ks:
            rate = statistics.median(rates[k])
            cells.append(f"{rate:8.0f} ({rate / reference:4.1f}x)")
        print(f"  {name:<7} {reference:8.0f} " + " ".join(f"{c:>16}" for c in cells), flush=True)
    step_gflops, peak_gflops = matmul_share(max(args.ks))
    print(f"critic 4x295, K={max(args.ks)}: gradient steps at {step_gflops:.1f} GFLOP/s, a 1024^3 sgemm at "
          f"{peak_gflops:.1f} GFLOP/s on this core: {100 * step_gflops / peak_gflops:.0f} % of the matmul peak")


if __name__ == "__main__":
    main()
