"""`sec-hpo train`: train one seeded agent from the paper's configuration or a run file, or with
`--engine batched` several seeds of it as one batch (hpo.agents.batched)."""
from __future__ import annotations

import argparse
from pathlib import Path

from envs.errors import InputError
from envs.registry import benchmark_names
from hpo.agents.schema import ALGOS, ENGINES, METHODS, PAPER_STEPS, help_table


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
    parser.add_argument("--config", metavar="paper|FILE",
                        help="'paper' or a run file (YAML) (default: paper; with --resume: the run's own)")
    parser.add_argument("--method", choices=METHODS, help="default: the file's, else sec-ddpg")
    parser.add_argument("--algo", choices=ALGOS, help="SB3 algorithm (default: the file's, else ddpg)")
    parser.add_argument("--seed", type=int, help="seed of everything random, in [0, 2**32 - 1] "
                                                 "(default: the file's, else 0)")
    parser.add_argument("--engine", choices=ENGINES, default="sb3",
                        help="sb3: one agent with stable-baselines3 (default); batched: the seeds of --seeds "
                             "as one batched computation, the same algorithm (grid or drive, ddpg/td3, "
                             "no checkpoints)")
    parser.add_argument("--seeds", metavar="SEEDS",
                        help="with --engine batched: the seeds of the batch, e.g. 0-7 or 0,3,5-7; --out is "
                             "then the folder of their run directories (default: runs)")
    parser.add_argument("--steps", type=int, help=f"training budget N in env steps (default: the file's, "
                                                  f"else the paper's {PAPER_STEPS:g})")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override one hyperparameter (repeatable)")
    parser.add_argument("--out", metavar="DIR",
                        help="run directory (default: runs/BENCHMARK-METHOD-ALGO-seedS)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint; its configuration, seed "
                             "and budget are read from DIR/config.json (options that contradict them are refused)")
    parser.add_argument("--checkpoint-every", type=int, metavar="STEPS",
                        help="checkpoint interval in env steps (default: N/20, at least 10000)")
    parser.add_argument("--eval-every", type=int, metavar="STEPS",
                        help="score the deterministic policy on --eval-testcase every STEPS env steps "
                             "(written to DIR/eval.csv)")
    parser.add_argument("--eval-testcase", metavar="NAME", help="test case of --eval-every (e.g. steady-state)")
    parser.add_argument("--tensorboard", metavar="DIR", help="also log to TensorBoard in DIR (SB3's logger)")
    parser.add_argument("--threads", type=int, help="torch threads (default: 1; with --resume: the run's)")
    parser.add_argument("--device", help="torch device: cpu, cuda or cuda:N (default: cpu; with --resume: the run's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (there is none unless "
                                                                   "stderr is a terminal)")
    parser.set_defaults(func=run)


# what the batched engine does not do (hpo.agents.batched: one uninterrupted batch, no callbacks)
SB3_ONLY_OPTIONS = {"resume": "--resume", "checkpoint_every": "--checkpoint-every", "eval_every": "--eval-every",
                    "eval_testcase": "--eval-testcase", "tensorboard": "--tensorboard"}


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
    from envs.registry import get_test_case
    from hpo.agents.rundir import read_run_record, run_id
    from hpo.agents.runfile import new_run, resumed_run
    from hpo.agents.schema import check_seed, check_threads
    from hpo.agents.training import train

    flags = {k: v for k, v in dict(benchmark=args.benchmark, method=args.method, algo=args.algo,
                                   steps=args.steps).items() if v is not None}
    config = parse_overrides(args.set)
    out = Path(args.out) if args.out else None
    if args.engine == "batched":
        return run_batched(args, flags, config, out)
    if args.seeds is not None:
        raise InputError("--seeds goes with --engine batched (one sb3 run trains one --seed)")
    record = None
    if args.resume and out is not None and (out / "config.json").is_file() and args.config is None:
        record = read_run_record(out)
        spec, seed = resumed_run(record, out, flags, config, args.seed)
    else:
        spec, seed = new_run(args.config, flags, config, args.seed)
    seed = check_seed(seed, "--seed")
    out = out or Path("runs") / run_id(spec, seed)
    if (args.eval_every is None) != (args.eval_testcase is None):
        raise InputError("--eval-every and --eval-testcase go together")
    if args.eval_every is not None and args.eval_every < 1:
        raise InputError(f"--eval-every = {args.eval_every} must be >= 1")
    eval_case = get_test_case(spec.benchmark, args.eval_testcase) if args.eval_testcase else None
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise InputError(f"--checkpoint-every = {args.checkpoint_every} must be >= 1")
    threads = args.threads if args.threads is not None else record.torch_threads if record else 1
    device = args.device if args.device is not None else record.device if record else "cpu"
    check_threads(threads)
    result = train(spec, seed=seed, out_dir=out, progress=not args.no_progress,
                   resume=args.resume, checkpoint_every=args.checkpoint_every, torch_threads=threads, device=device,
                   eval_every=args.eval_every, eval_test_case=eval_case, tensorboard_dir=args.tensorboard)
    last = result.curve.iloc[-1]
    episode = f"unfinished episode ({last['length']} steps)" if last["partial"] else "episode"
    print(f"trained {spec.benchmark} {spec.method} ({spec.algo}) seed {seed} for {spec.steps} steps "
          f"-> {out}; last {episode}'s task reward {last['reward_task']:.5f}")
    return 0


def run_batched(args: argparse.Namespace, flags: dict, config: dict, out: Path | None) -> int:
    """`train --engine batched`: the seeds as one batch, one run directory per seed under `out`."""
    from hpo.agents.batched.training import train_batched
    from hpo.agents.rundir import RunDirectory
    from hpo.agents.runfile import new_run
    from hpo.agents.schema import parse_seeds

    for name, option in SB3_ONLY_OPTIONS.items():
        if getattr(args, name) not in (None, False):
            raise InputError(f"{option} is not available with --engine batched; use --engine sb3")
    if args.seed is not None and args.seeds is not None:
        raise InputError("--seed and --seeds: give one (--seeds for a batch)")
    spec, seed = new_run(args.config, flags, config, None)
    seeds = parse_seeds(args.seeds) if args.seeds is not None else [seed]
    threads = args.threads if args.threads is not None else 1
    out = out or Path("runs")
    paths = train_batched(spec, seeds, out, device=args.device or "cpu", progress=not args.no_progress,
                          torch_threads=threads)
    rewards = ", ".join(f"{RunDirectory(path).read_curve().iloc[-1]['reward_task']:.5f}" for path in paths)
    print(f"trained {spec.benchmark} {spec.method} ({spec.algo}) seeds {args.seeds or seed} as one batch for "
          f"{spec.steps} steps -> {len(paths)} run directories in {out}; last episode's task reward per seed: "
          f"{rewards}")
    return 0
