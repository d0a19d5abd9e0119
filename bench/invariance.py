"""Batch invariance on this machine: is a member's float32 forward and backward of a stacked
layer bit-identical whatever its population? Measured per formulation, per condition.

A member (odd widths, rows of a real minibatch) is computed alone (population of 1, its own
sizes) and then in populations where something changed: (a) its hidden width zero-padded (the
layer's outputs), (b) its inputs zero-padded, (c) its minibatch rows padded (rows masked out:
zero upstream gradient), (d) other batchmates at the same sizes, (e) population sizes 2, 3, 8,
33, (f) another slot. Reported per formulation: in how many of the random cases the member's
numbers differed at all, and by how much at most (forward output; weight, bias and input
gradients). Then (g) depth, optimiser steps on padded parameters, per-member learning rates,
elementwise kernels' vector body vs scalar tail, and the time per update padded vs unpadded.

    python -m bench.invariance [--cases 12] [--threads 1]
"""
from __future__ import annotations

import argparse
import collections
import random
import statistics
import time

import numpy as np
import torch

from hpo.agents.batched.networks import padded_width
from hpo.agents.batched.population_networks import contraction_edges, padded_contraction

GRADIENTS = ("output", "weight grad", "bias grad", "input grad")


# --- formulations of one stacked layer: forward and backward of y = x W^T + b ---------------------

def bmm_layer(x, w, b, g):
    """The batched engine's ops (baddbmm forward; bmm input and weight gradients; sum for the bias)."""
    return (torch.baddbmm(b[:, None, :], x, w.transpose(1, 2)), torch.bmm(x.transpose(1, 2), g).transpose(1, 2),
            g.sum(1), torch.bmm(g, w))


def matmul_layer(x, w, b, g):
    return x @ w.transpose(-1, -2) + b[:, None, :], (g.transpose(-1, -2) @ x), g.sum(1), g @ w


def einsum_layer(x, w, b, g):
    return (torch.einsum("kri,koi->kro", x, w) + b[:, None, :], torch.einsum("kro,kri->koi", g, x), g.sum(1),
            torch.einsum("kro,koi->kri", g, w))


def loop_layer(x, w, b, g):
    """One member at a time: nn.Linear's kernels (SB3's), on each member's padded tensors."""
    outs = [[torch.nn.functional.linear(x[k], w[k], b[k]), g[k].T @ x[k], g[k].sum(0), g[k] @ w[k]]
            for k in range(x.shape[0])]
    return tuple(torch.stack(parts) for parts in zip(*outs))


def blocked_layer(x, w, b, g):
    """The population's ops: every contraction block by block on the fixed grid."""
    def blocked(a, c, out):
        edges = contraction_edges(a.shape[2])
        for lo, hi in zip(edges, edges[1:]):
            out.baddbmm_(a[:, :, lo:hi], c[:, lo:hi, :])
        return out
    y = blocked(x, w.transpose(1, 2), b[:, None, :].expand(x.shape[0], x.shape[1], -1).clone())
    grad_w = blocked(g.transpose(1, 2), x, torch.zeros_like(w))
    ones = torch.ones(x.shape[0], 16, x.shape[1])
    grad_b = blocked(ones, g, torch.zeros(x.shape[0], 16, g.shape[2]))[:, 0]
    grad_x = blocked(g, w, torch.zeros_like(x))
    return y, grad_w, grad_b, grad_x


# name -> (layer, how a width is stored alone, how rows are stored alone)
FORMULATIONS = {
    "baddbmm/bmm, real widths": (bmm_layer, lambda n: n, lambda n: n),
    "torch.matmul broadcasting": (matmul_layer, lambda n: n, lambda n: n),
    "einsum": (einsum_layer, lambda n: n, lambda n: n),
    "per-member loop (F.linear)": (loop_layer, lambda n: n, lambda n: n),
    "baddbmm/bmm, widths padded to 16": (bmm_layer, padded_width, lambda n: n),
    "blocked contraction grid": (blocked_layer, padded_contraction, padded_contraction),
}


def member_in_population(layer, member, sizes, K, slot, mates, g):
    """Member (x, w, b, gy) at `slot` of K, every tensor padded to `sizes` (rows, in, out)."""
    rows, n_in, n_out = sizes
    tensors = [torch.zeros(K, rows, n_in), torch.zeros(K, n_out, n_in), torch.zeros(K, n_out), torch.zeros(K, rows,
                                                                                                           n_out)]
    for k in range(K):
        parts = member if k == slot else mates[k % len(mates)]
        for full, part in zip(tensors, parts):
            full[(k,) + tuple(slice(0, s) for s in part.shape)] = part
    results = layer(*tensors)
    x, w = member[0], member[1]
    real = [(x.shape[0], w.shape[0]), tuple(w.shape), (w.shape[0],), tuple(x.shape)]
    return [r[(slot,) + tuple(slice(0, s) for s in shape)] for r, shape in zip(results, real)]


def layer_invariance(cases: int, seed: int = 0) -> dict:
    rng, g = random.Random(seed), torch.Generator().manual_seed(seed)
    table = collections.defaultdict(lambda: collections.defaultdict(lambda: [0, 0, 0.0]))
    for _ in range(cases):
        rows, n_in, n_out = rng.choice([1, 37, 64, 261]), rng.choice([9, 33, 39, 57, 100]), rng.choice([1, 6, 25, 64,
                                                                                                        295])
        member = (torch.randn(rows, n_in, generator=g), torch.randn(n_out, n_in, generator=g) / n_in ** 0.5,
                  torch.randn(n_out, generator=g), torch.randn(rows, n_out, generator=g))
        mates = [tuple(torch.randn(t.shape, generator=g) for t in member) for _ in range(3)]
        pad_rows, pad_in, pad_out = rng.randint(1, 300), rng.randint(1, 120), rng.randint(1, 120)
        for name, (layer, width, row_count) in FORMULATIONS.items():
            base = (row_count(rows), width(n_in), width(n_out))
            reference = member_in_population(layer, member, base, 1, 0, mates, g)
            conditions = {
                "(a) hidden width padded": (1, 0, (base[0], base[1], width(n_out + pad_out))),
                "(b) inputs padded": (1, 0, (base[0], width(n_in + pad_in), base[2])),
                "(c) rows padded": (1, 0, (row_count(rows + pad_rows), base[1], base[2])),
                "(d) other batchmates, K=3": (3, 0, base),
                "(e) K=2": (2, 0, base), "(e) K=8": (8, 0, base), "(e) K=33": (33, 0, base),
                "(f) slot 2 of 3": (3, 2, base), "(f) slot 31 of 33": (33, 31, base),
            }
            for condition, (K, slot, sizes) in conditions.items():
                if condition.startswith("(d)"):
                    mates = [tuple(torch.randn(t.shape, generator=g) for t in member) for _ in range(3)]
                got = member_in_population(layer, member, sizes, K, slot, mates, g)
                for part, a, b in zip(GRADIENTS, got, reference):
                    diff = (a - b).abs().max().item()
                    entry = table[name][(condition, part)]
                    entry[0] += 1
                    entry[1] += diff > 0
                    entry[2] = max(entry[2], diff)
    return table


def print_layer_table(table: dict) -> None:
    for name, entries in table.items():
        print(f"\n{name}: cases differing / cases, max |diff| (forward output; weight, bias, input gradients)")
        for condition in dict.fromkeys(c for c, _ in entries):
            cells = [entries[(condition, part)] for part in GRADIENTS]
            text = "  ".join(f"{bad:2d}/{n} {mx:7.1e}" for n, bad, mx in cells)
            print(f"  {condition:28s} {text}")


# --- (g) depth ----------------------------------------------------------------------------------------

def depth_padding(g: torch.Generator) -> None:
    """A 1-hidden-layer member in a 3-layer population: identity layers vs skipping by a select."""
    slope, width, rows = 0.208, 32, 64
    w0, b0 = torch.randn(width, 16, generator=g) / 4, torch.randn(width, generator=g) * 0.1
    w1, b1 = torch.randn(16, width, generator=g) / 6, torch.randn(16, generator=g) * 0.1
    x = torch.randn(rows, 16, generator=g)
    leaky = lambda h, s: torch.where(h > 0, h, h * s)
    reference = leaky(x @ w0.T + b0, slope) @ w1.T + b1
    eye = torch.eye(width)
    through_identity = lambda s: leaky(leaky(leaky(x @ w0.T + b0, slope) @ eye.T, s) @ eye.T, s) @ w1.T + b1
    h = leaky(x @ w0.T + b0, slope)
    skipped = torch.where(torch.tensor(False), leaky(h @ eye.T, slope), h)
    skipped = torch.where(torch.tensor(False), leaky(skipped @ eye.T, slope), skipped) @ w1.T + b1
    print("\n(g) depth: a 1-layer member padded to 3 hidden layers; max |output - unpadded output|")
    gap = (through_identity(slope) - reference).abs().max().item()
    print(f"  identity layers + LeakyReLU(slope {slope}): {gap:.1e}"
          "  (negative activations scaled by the slope again: wrong, not round-off)")
    print(f"  identity layers + LeakyReLU(slope 1):      {(through_identity(1.0) - reference).abs().max().item():.1e}")
    print(f"  skipping the layers (torch.where):          {(skipped - reference).abs().max().item():.1e}")
    taus = np.exp(np.random.default_rng(0).uniform(np.log(1e-4), np.log(0.3), 20000))
    one = torch.ones(1)
    drifted = sum(((one * (1 - tau)).add(one, alpha=tau) != 1).item() for tau in taus)
    print(f"  an identity weight (1) under SB3's Polyak update target * (1 - tau) + tau * 1: moved for {drifted} of "
          f"{len(taus)} taus in [1e-4, 0.3] (the FMA rounds 1 + e, |e| <= 2^-25, back to 1)")


# --- optimisers on padded parameters, per-member learning rates ----------------------------------------

def optimiser_findings(g: torch.Generator) -> None:
    from hpo.agents.batched.population_optim import MemberOptimizer
    print("\noptimisers: 5 members x 999 parameters (30 % padding: zero, zero gradient), 200 steps, per-member")
    print("learning rates 1e-6..5e-2, members stepping at random times; vs torch.optim per member with its scalar lr")
    rates = np.array([3.75e-4, 1e-3, 3.13e-4, 5e-2, 1e-6])
    for kind in ("Adam", "RMSprop", "SGD"):
        init = torch.randn(5, 999, generator=g)
        padding = torch.rand(5, 999, generator=g) < 0.3
        init[padding] = 0
        flat = init.clone()
        flat.grad = torch.zeros_like(flat)
        ours = MemberOptimizer(flat, [kind] * 5)
        refs = [init[k].clone() for k in range(5)]
        for p in refs:
            p.grad = torch.zeros_like(p)
        theirs = [getattr(torch.optim, kind)([p], lr=rate) for p, rate in zip(refs, rates)]
        # an unpadded run of member 0: its real entries only
        real = init[0][~padding[0]].clone()
        real.grad = torch.zeros_like(real)
        unpadded = getattr(torch.optim, kind)([real], lr=rates[0])
        steps = np.random.default_rng(0)
        for _ in range(200):
            grad = (torch.randn(5, 999, generator=g) * 10.0 ** torch.randint(-4, 2, (5, 1),
                                                                             generator=g)).masked_fill(padding, 0)
            active = steps.random(5) < 0.7
            active[0] = True
            flat.grad.copy_(grad)
            ours.step(rates, active)
            for k in np.flatnonzero(active):
                refs[k].grad.copy_(grad[k])
                theirs[k].step()
            real.grad.copy_(grad[0][~padding[0]])
            unpadded.step()
        diff = (flat - torch.stack(refs)).abs()
        print(f"  {kind:8s} vs torch.optim: {int((diff > 0).sum())} entries differ (max {diff.max().item():.1e}); "
              f"padded entries nonzero: ours {int((flat[padding] != 0).sum())}, "
              f"torch.optim's {int((torch.stack(refs)[padding] != 0).sum())}; "
              f"member 0 vs its unpadded run: {int((flat[0][~padding[0]] != real).sum())} differ")
    a, b = torch.randn(1 << 16, generator=g), torch.randn(1 << 16, generator=g)
    s = torch.tensor(2.61e-3)
    fused = (a.double() + s.double() * b.double()).float()
    added = torch.add(a, b, alpha=2.61e-3)
    print(f"  torch.add(a, b, alpha=s) differs from fma(s, b, a) in {int((added != fused).sum())}"
          f" and from a + s*b (two roundings) in {int((added != a + s * b).sum())} of {a.numel()}")
    m, d = torch.rand(4096, generator=g), torch.rand(4096, generator=g) + 0.1
    value = -3.7e-4
    ref = torch.addcdiv(torch.zeros(4096), m, d, value=value)
    print(f"  addcdiv(p, m, d, value=v) vs (v m) / d: {int((ref != (m * torch.tensor(value)) / d).sum())} differ; "
          f"vs v (m / d): {int((ref != torch.tensor(value) * (m / d)).sum())} differ (of 4096)")


def elementwise_tails(g: torch.Generator) -> None:
    """Elementwise kernels run a vector body and a scalar tail: the same numbers?"""
    x, y = torch.randn(4096, generator=g) * 3, torch.randn(4096, generator=g)
    ops = {"tanh": lambda a, b: torch.tanh(a), "leaky_relu": lambda a, b: torch.nn.functional.leaky_relu(a, 0.208),
           "lerp (Adam m)": lambda a, b: torch.lerp(a, b, 0.1),
           "addcmul (Adam v)": lambda a, b: (a * 0.999).addcmul(b, b, value=1e-3),
           "add(alpha) (Polyak)": lambda a, b: torch.add(a, b, alpha=2.61e-3), "sqrt": lambda a, b: a.abs().sqrt()}

    def rowwise(op):
        return torch.cat([op(x[i:i + 1], y[i:i + 1]) for i in range(4096)])

    print("\nelementwise: each of 4096 elements in a long tensor (vector body) vs alone (scalar path):")
    print("  " + ", ".join(f"{name} {int((op(x, y) != rowwise(op)).sum())}"
                           for name, op in ops.items()) + " differ")


# --- cost ----------------------------------------------------------------------------------------------

def update_times(repeats: int = 5) -> None:
    """ms per update, side by side in alternation: today's batched engine (widths padded to 16,
    plain bmm) and the population (blocked grid) on 8 identical members; and 8 different members
    as one padded population vs each alone (the sum of 8 updates)."""
    from hpo.agents import schema
    from hpo.agents.batched import learner as batched_learner
    from hpo.agents.batched import training as batched_training
    from hpo.agents.batched.population import PopulationTD3
    from hpo.agents.batched.population_networks import padded_contraction as pad

    def timed(update, batch, reps=10):
        update(*batch)
        start = time.perf_counter()
        for _ in range(reps):
            update(*batch)
        return (time.perf_counter() - start) / reps * 1e3

    g = torch.Generator().manual_seed(0)

    def batch_for(obs_width, act_width, rows, K):
        return (torch.randn(K, rows, obs_width, generator=g), torch.rand(K, rows, act_width, generator=g) * 2 - 1,
                torch.randn(K, rows, obs_width, generator=g), torch.zeros(K, rows, 1), -torch.rand(K, rows, 1,
                                                                                                   generator=g))

    same = schema.RunSpec("grid", "sec-ddpg", "ddpg", 100_000, {"critic_layers": 2, "critic_neurons": 64})
    models = [batched_training.build_sb3_model(same, seed, "cpu") for seed in range(8)]
    engine = batched_learner.BatchedTD3(models, same.config)
    population = PopulationTD3(models, [same.config] * 8)
    B = same.config["batch_size"]
    members = np.arange(8)
    b_engine = batch_for(engine.actor.in_features, engine.actor.out_features, B, 8)
    b_pop = batch_for(population.obs_width, population.action_width, pad(B), 8)
    pop_update = lambda *t: population.update(*t, members=members, rows=np.full(8, B), learning_rates=np.full(8, 3e-4))
    times = {"batched engine": [], "population": []}
    for r in range(repeats):
        for name in (list(times) if r % 2 == 0 else list(times)[::-1]):
            times[name].append(timed(engine.update, b_engine) if name == "batched engine" else timed(pop_update, b_pop))
    print("\ncost, 8 identical members (actor 2x25, critic 2x64, batch 261), ms per update, medians of "
          f"{repeats} alternating runs: batched engine {statistics.median(times['batched engine']):.1f}, "
          f"population {statistics.median(times['population']):.1f}")

    configs = [{"actor_neurons": a, "critic_neurons": c, "critic_layers": l, "batch_size": bs, "past_measurements": xi}
               for a, c, l, bs, xi in ((25, 64, 2, 261, 5), (40, 48, 3, 37, 2), (16, 100, 1, 100, 8), (10, 30, 4, 16,
                                                                                                       0),
                                       (12, 20, 1, 24, 1), (20, 20, 2, 50, 5), (30, 36, 2, 80, 5), (64, 128, 2, 128,
                                                                                                    3))]
    specs = [schema.RunSpec("grid", "sec-ddpg", "ddpg", 100_000, c) for c in configs]
    models = [batched_training.build_sb3_model(s, k, "cpu") for k, s in enumerate(specs)]
    mixed = PopulationTD3(models, [s.config for s in specs])
    alone = [PopulationTD3([m], [s.config]) for m, s in zip(models, specs)]
    rows = np.array([c["batch_size"] for c in configs])
    b_mixed = batch_for(mixed.obs_width, mixed.action_width, pad(int(rows.max())), 8)
    b_alone = [batch_for(p.obs_width, p.action_width, pad(int(n)), 1) for p, n in zip(alone, rows)]
    times = {"padded population": [], "each alone": []}
    for r in range(repeats):
        for name in (list(times) if r % 2 == 0 else list(times)[::-1]):
            if name == "padded population":
                times[name].append(timed(lambda *t: mixed.update(*t, members=members, rows=rows,
                                                                 learning_rates=np.full(8, 3e-4)), b_mixed))
            else:
                times[name].append(sum(timed(lambda *t: p.update(*t, members=np.arange(1), rows=rows[k:k + 1],
                                                                 learning_rates=np.full(1, 3e-4)), b, reps=5)
                                       for k, (p, b) in enumerate(zip(alone, b_alone))))
    print("cost, 8 different members (actor 10-64 wide, critic 1-4 x 20-128, batch 16-261, xi 0-8), ms per update "
          f"of all 8: one padded population {statistics.median(times['padded population']):.1f}, "
          f"each member alone (sum) {statistics.median(times['each alone']):.1f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.invariance", description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=12, help="random member shapes per formulation")
    parser.add_argument("--threads", type=int, default=1, help="torch (MKL) threads")
    parser.add_argument("--skip-timing", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, {args.threads} thread(s), "
          f"MKL {torch.backends.mkl.is_available()}, oneDNN {torch.backends.mkldnn.is_available()}")
    print_layer_table(layer_invariance(args.cases))
    g = torch.Generator().manual_seed(1)
    depth_padding(g)
    optimiser_findings(g)
    elementwise_tails(g)
    if not args.skip_timing:
        update_times()


if __name__ == "__main__":
    main()
