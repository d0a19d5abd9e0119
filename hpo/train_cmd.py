"""`sec-hpo train`: train one seeded agent from the paper's configuration or a run file."""
from __future__ import annotations

import argparse

from envs.errors import InputError
from envs.registry import benchmark_names
from hpo.schema import ALGOS, METHODS, PAPER_STEPS, help_table


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "train", help="train an agent (SEC-DDPG or DDPG) and save model, learning curve and checkpoints",
        description="Train one agent. --config paper is the paper's best configuration (the defaults\n"
                    "below) for the chosen benchmark and method; --config FILE is a run file (studies/).\n"
                    "Command-line options override the file. The run directory gets config.json,\n"
                    "status.json, curve.csv/.parquet, model.zip and, while running, checkpoint/.",
        epilog="hyperparameters (--set NAME=VALUE; step-valued ones are fractions of the budget N):\n"
               + help_table(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--benchmark", choices=benchmark_names(), help="benchmark (default: the file's, else grid)")
    parser.add_argument("--config", default="paper", metavar="paper|FILE",
                        help="'paper' or a run file (YAML) (default: paper)")
    parser.add_argument("--method", choices=METHODS, help="default: the file's, else sec-ddpg")
    parser.add_argument("--algo", choices=ALGOS, help="SB3 algorithm (default: the file's, else ddpg)")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything random (default: 0)")
    parser.add_argument("--steps", type=int, help=f"training budget N in env steps (default: the file's, "
                                                  f"else the paper's {PAPER_STEPS:g})")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override one hyperparameter (repeatable)")
    parser.add_argument("--out", metavar="DIR",
                        help="run directory (default: runs/BENCHMARK-METHOD-ALGO-seedS)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (same options as before)")
    parser.add_argument("--checkpoint-every", type=int, metavar="STEPS",
                        help="checkpoint interval in env steps (default: N/20, at least 10000)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def parse_overrides(pairs: list[str]) -> dict[str, str]:
    """--set NAME=VALUE pairs; values stay strings and are converted by the schema."""
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            raise InputError(f"--set {pair!r}: expected NAME=VALUE")
        out[name.strip()] = value.strip()
    return out


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hpo.runs import run_id
    from hpo.schema import RunSpec, read_run_file
    from hpo.training import train

    overrides = dict(benchmark=args.benchmark, method=args.method, algo=args.algo, steps=args.steps,
                     config=parse_overrides(args.set))
    if args.config == "paper":
        spec = RunSpec(**{k: v for k, v in overrides.items() if v is not None})
    else:
        spec = read_run_file(args.config, **overrides)
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise InputError(f"--checkpoint-every = {args.checkpoint_every} must be >= 1")
    if args.threads < 1:
        raise InputError(f"--threads = {args.threads} must be >= 1")
    out = Path(args.out or Path("runs") / run_id(spec, args.seed))
    result = train(spec, seed=args.seed, out_dir=out, progress=not args.no_progress, resume=args.resume,
                   checkpoint_every=args.checkpoint_every, torch_threads=args.threads, device=args.device)
    last = result.curve["reward_task"].iloc[-1] if len(result.curve) else float("nan")
    print(f"trained {spec.benchmark} {spec.method} ({spec.algo}) seed {args.seed} for {spec.steps} steps "
          f"-> {out}; last episode's task reward {last:.5f}")
    return 0
