"""`sec-hpo evaluate`: score a controller (a baseline PI or a trained agent) on a test case."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="score a controller on a benchmark test case",
        description="Run a controller on a fixed, seeded test case and print the paper's metric (mean "
                    "per-step task reward, gamma = 0) and the same metric on the noise-free signals.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--env", default="grid", choices=("grid", "drive"), help="benchmark")
    parser.add_argument("--controller", default="pi", choices=("pi",), help="baseline controller")
    parser.add_argument("--agent", metavar="DIR",
                        help="a trained agent's run directory (sec-hpo train --out); its stored config gives "
                             "the benchmark, and --env and --controller are not used")
    parser.add_argument("--testcase", default="steady-state",
                        help="grid: steady-state, load-steps, validation, hpo; drive: steady-state, "
                             "references, reference-changes, hpo")
    parser.add_argument("--load-profile", metavar="FILE.csv",
                        help="grid only: run a user load profile (columns step,r_load_ohm) instead of --testcase")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--trace", metavar="FILE.csv", help="write the time series of the run to this CSV")
    parser.set_defaults(func=run)


def make_baseline(benchmark: str, name: str):
    if benchmark == "grid":
        from envs.pi import GridCascadePI
        return GridCascadePI()
    from envs.drive_pi import DrivePI
    return DrivePI()


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from envs.errors import InputError
    from envs.testcases import get_test_case

    # checked before the run, so a bad --trace path does not throw the finished run away
    if args.trace and not Path(args.trace).resolve().parent.is_dir():
        raise InputError(f"--trace {args.trace}: directory {Path(args.trace).resolve().parent} does not exist")
    if args.agent:
        from hpo.evaluation import load_agent
        agent = load_agent(args.agent)
        benchmark, controller = agent.benchmark, agent.controller()
        label = f"{benchmark} {agent.record.method} agent {args.agent}"
    else:
        benchmark, controller = args.env, make_baseline(args.env, args.controller)
        label = f"{args.env} {args.controller}"
    if args.load_profile:
        if benchmark != "grid":
            raise InputError("--load-profile is for the grid benchmark only")
        case = get_test_case("grid", "profile", path=args.load_profile)
    else:
        case = get_test_case(benchmark, args.testcase)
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
    print(f"{label} on {result.test_case}: mean reward {result.mean_reward:.5g} "
          f"(noise-free {result.mean_reward_noise_free:.5g})")
    for name, value in result.window_rewards.items():
        print(f"  window {name}: {value:.5g}")
