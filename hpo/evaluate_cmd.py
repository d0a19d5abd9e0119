"""`sec-hpo evaluate`: score a controller (a baseline PI or a trained agent) on a test case."""
from __future__ import annotations

import argparse
import json

from envs.registry import benchmark_names, get_benchmark


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="score a controller on a benchmark test case",
        description="Run a controller on a fixed, seeded test case and print the paper's metric (mean "
                    "per-step task reward, gamma = 0), the same metric on the noise-free signals and the "
                    "control metrics (RMS tracking error, offset per axis, in V or A).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    names = benchmark_names()
    parser.add_argument("--benchmark", "--env", dest="benchmark", default=names[0], choices=names,
                        help="benchmark")
    parser.add_argument("--controller", default="pi", choices=("pi",), help="baseline controller")
    parser.add_argument("--agent", metavar="DIR",
                        help="a trained agent's run directory (sec-hpo train --out); its stored config gives "
                             "the benchmark, and --benchmark and --controller are not used")
    parser.add_argument("--testcase", default="steady-state",
                        help="; ".join(f"{name}: {', '.join(get_benchmark(name).test_case_names())}"
                                       for name in names))
    parser.add_argument("--load-profile", metavar="FILE.csv",
                        help="run a user load profile (columns step,r_load_ohm) instead of --testcase "
                             f"(for {', '.join(name for name in names if 'profile' in get_benchmark(name).option_test_cases)})")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--trace", metavar="FILE.csv", help="write the time series of the run to this CSV")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from envs.errors import InputError

    # checked before the run, so a bad --trace path does not throw the finished run away
    if args.trace and not Path(args.trace).resolve().parent.is_dir():
        raise InputError(f"--trace {args.trace}: directory {Path(args.trace).resolve().parent} does not exist")
    if args.agent:
        from hpo.evaluation import load_agent
        agent = load_agent(args.agent)
        benchmark, controller = get_benchmark(agent.benchmark), agent.controller()
        label = f"{benchmark.name} {agent.record.method} agent {args.agent}"
    else:
        benchmark = get_benchmark(args.benchmark)
        controller = benchmark.baseline()
        label = f"{benchmark.name} {args.controller}"
    if args.load_profile:
        if "profile" not in benchmark.option_test_cases:
            raise InputError(f"--load-profile: the {benchmark.name} benchmark has no load-profile test case")
        case = benchmark.test_case("profile", path=args.load_profile)
    else:
        case = benchmark.test_case(args.testcase)
    result = case.run(controller, trace=bool(args.trace))
    if args.trace:
        result.trace.to_csv(args.trace, index=False)
    print_result(result, as_json=args.json, label=label)
    return 0


def print_result(result, as_json: bool, label: str) -> None:
    summary = result.summary()
    if as_json:
        print(json.dumps(summary))
        return
    offsets = ", ".join(f"{axis} {value:.4g}" for axis, value in result.offset.items())
    print(f"{label} on {result.test_case}: mean reward {result.mean_reward:.5g} "
          f"(noise-free {result.mean_reward_noise_free:.5g}); RMS error {result.rms_error:.4g}, offset {offsets}")
    for name, value in result.window_rewards.items():
        print(f"  window {name}: {value:.5g}")
