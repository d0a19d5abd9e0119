"""Training speed: SEC-DDPG vs plain DDPG env steps/s, and FLOP/s of one gradient step.

1. Training throughput (env steps per CPU second, one gradient step per env step as in the
   paper) of SEC-DDPG and DDPG with the same hidden layers on the same grid env, trained in
   alternating chunks; the SEC overhead is the median ratio of paired chunks (goal: <= 5 %).
   Whole-run wall-clock rates on a shared 2-core machine vary by +-10 %, more than the
   effect. The bare env stacks (random actions, no learning) are timed too, to show where
   the overhead sits.
2. One DDPG gradient step with the paper's networks (actor 2 x 25, critic 4 x 295, batch 261):
   its FLOPs (torch's FlopCounterMode), its achieved FLOP/s, and the FLOP/s of the same matrix
   multiplies (the shapes it dispatched) run back to back; their ratio is the share of the
   matmul speed that the SB3 update reaches.

    python -m bench.bench_training [--steps 6000] [--chunk 500] [--grad-steps 100]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from hpo.agents import build, schema
from hpo.agents.callbacks import DivergenceGuard, LossGuard, SecSchedule, find_sec_wrapper

SMALL_NETS = {"critic_layers": 2, "critic_neurons": 64}   # studies/runs/small_grid_*.yaml
ATEN = torch.ops.aten


def paired_training_chunks(steps: int, chunk: int, nets: dict | None = None) -> dict[str, list[float]]:
    """CPU seconds per `chunk` env steps of SEC-DDPG and DDPG training with networks `nets`
    (schema fields; default SMALL_NETS, {} for the paper's), measured in alternation.

    The two agents train side by side in one process, chunk after chunk (the order swapped every
    time), so a slow spell of the shared machine hits both alike; each chunk is train()'s loop
    (same env stack, divergence guard and SEC schedule) continued with learn().
    """
    models, callbacks = {}, {}
    for method in ("sec-ddpg", "ddpg"):
        config = schema.validate(SMALL_NETS if nets is None else nets, method)
        env = DivergenceGuard(build.make_training_env("grid", config, method, total_steps=steps))
        models[method] = build.build_model(config, env, algo="ddpg", seed=0, total_steps=steps)
        sec = find_sec_wrapper(env)
        callbacks[method] = [LossGuard()] + ([SecSchedule(sec)] if sec is not None else [])
    seconds: dict[str, list[float]] = {m: [] for m in models}
    for k in range(steps // chunk):
        for method in (list(models) if k % 2 == 0 else list(models)[::-1]):
            start = time.process_time()
            models[method].learn(chunk, callback=callbacks[method], reset_num_timesteps=k == 0)
            seconds[method].append(time.process_time() - start)
    return seconds


def env_steps_per_s(method: str, steps: int) -> float:
    config = schema.validate({}, method)
    env = build.make_training_env("grid", config, method, total_steps=steps)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(steps,) + env.action_space.shape)
    start = time.perf_counter()
    for action in actions:
        if env.step(action.astype(np.float32))[3]:
            env.reset()
    return steps / (time.perf_counter() - start)


class MatmulShapes(TorchDispatchMode):
    """Records the operand shapes of every (add)mm dispatched while active."""

    def __init__(self):
        super().__init__()
        self.shapes: list[tuple[tuple[int, ...], tuple[int, ...]]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is ATEN.mm.default:
            self.shapes.append((tuple(args[0].shape), tuple(args[1].shape)))
        elif func is ATEN.addmm.default:
            self.shapes.append((tuple(args[1].shape), tuple(args[2].shape)))
        return func(*args, **(kwargs or {}))


def paper_model_with_data(seed: int = 0):
    """DDPG with the paper's networks on the SEC grid env, its replay buffer holding 2000 steps."""
    config = schema.validate({"learning_starts": 2000}, "sec-ddpg")
    env = build.make_training_env("grid", config, "sec-ddpg", total_steps=100_000)
    model = build.build_model(config, env, algo="ddpg", seed=seed, total_steps=100_000)
    model.learn(2000)   # warm-up only: random actions fill the buffer, no update yet
    return model, config


def gradient_step_flops(grad_steps: int) -> dict[str, float]:
    model, config = paper_model_with_data()
    per_call = config["train_freq"]   # SB3 runs train_freq gradient steps per update call
    model.train(gradient_steps=per_call, batch_size=config["batch_size"])   # warm caches
    with FlopCounterMode(display=False) as counter:
        model.train(gradient_steps=1, batch_size=config["batch_size"])
    flops = counter.get_total_flops()
    with MatmulShapes() as recorder:
        model.train(gradient_steps=1, batch_size=config["batch_size"])
    calls = max(1, grad_steps // per_call)
    start = time.perf_counter()
    for _ in range(calls):
        model.train(gradient_steps=per_call, batch_size=config["batch_size"])
    step_s = (time.perf_counter() - start) / (calls * per_call)

    operands = [(torch.randn(a), torch.randn(b)) for a, b in recorder.shapes]
    matmul_flops = sum(2 * a.shape[0] * a.shape[1] * b.shape[1] for a, b in operands)
    reps = max(1, grad_steps)
    for a, b in operands:
        torch.mm(a, b)
    start = time.perf_counter()
    for _ in range(reps):
        for a, b in operands:
            torch.mm(a, b)
    matmul_s = (time.perf_counter() - start) / reps
    return {"step_ms": step_s * 1e3, "flops": flops, "matmul_flops": matmul_flops, "n_matmuls": len(operands),
            "step_flops_per_s": flops / step_s, "matmul_flops_per_s": matmul_flops / matmul_s}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_training", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6000, help="training env steps per method")
    parser.add_argument("--chunk", type=int, default=500, help="env steps per timed chunk")
    parser.add_argument("--grad-steps", type=int, default=100, help="gradient steps timed with the paper's networks")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    seconds = paired_training_chunks(args.steps, args.chunk)
    # the first chunk holds the random warm-up without updates: leave it out
    rate = {m: args.chunk / statistics.median(v[1:]) for m, v in seconds.items()}
    overhead = statistics.median(s / d for s, d in zip(seconds["sec-ddpg"][1:], seconds["ddpg"][1:])) - 1
    print(f"training, actor 2x25 / critic 2x64, {args.steps} steps each in chunks of {args.chunk}, 1 thread:")
    for method, value in rate.items():
        print(f"  {method:<9} {value:6.1f} env steps per CPU second (median over chunks)")
    print(f"  SEC overhead {100 * overhead:+.1f} % (median of paired chunk ratios; goal <= 5 %)")
    env_speed = {m: env_steps_per_s(m, 20_000) for m in rate}
    print(f"  bare env stacks: SEC {env_speed['sec-ddpg']:.0f} vs plain {env_speed['ddpg']:.0f} steps/s "
          f"({1e6 / env_speed['sec-ddpg'] - 1e6 / env_speed['ddpg']:+.1f} us per step)")

    g = gradient_step_flops(args.grad_steps)
    print("gradient step, paper networks (actor 2x25, critic 4x295, batch 261), 1 thread:")
    print(f"  {g['step_ms']:.2f} ms, {g['flops'] / 1e9:.3f} GFLOP (matmuls alone {g['matmul_flops'] / 1e9:.3f} "
          f"GFLOP in {g['n_matmuls']} (add)mm) -> {g['step_flops_per_s'] / 1e9:.2f} GFLOP/s")
    print(f"  the same matmuls back to back: {g['matmul_flops_per_s'] / 1e9:.2f} GFLOP/s; "
          f"ratio {g['step_flops_per_s'] / g['matmul_flops_per_s']:.2f}")


if __name__ == "__main__":
    main()
