"""`sec-hpo evaluate`: score controllers (the baseline PI, trained agents) on test cases, one table."""
from __future__ import annotations

import argparse
from typing import Any

from envs.errors import InputError
from envs.registry import benchmark_names, get_benchmark


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="score controllers on benchmark test cases",
        description="Run controllers (the baseline PI and/or trained agents) on fixed, seeded test cases and "
                    "print one table: the paper's metric (mean per-step task reward, gamma = 0), the same "
                    "metric on the noise-free signals (where the plant has measurement noise) and the control "
                    "metrics (RMS tracking error, offset per axis, in V or A), one row per controller and test case.")
    names = benchmark_names()
    parser.add_argument("--benchmark", "--env", dest="benchmark", choices=names,
                        help=f"benchmark (default: the agents' benchmark, else {names[0]})")
    parser.add_argument("--controller", choices=("pi",),
                        help="the benchmark's baseline PI (the paper's gains): evaluated when no --agent is given, "
                             "and as a row beside the agents when given with --agent")
    parser.add_argument("--agent", metavar="DIR", action="append", default=[],
                        help="a trained agent's run directory (sec-hpo train --out); repeatable, all agents of one "
                             "benchmark (their stored config gives it)")
    parser.add_argument("--testcase", metavar="NAME", action="append",
                        help="test case, repeatable (default: steady-state); "
                             + "; ".join(f"{name}: {', '.join(get_benchmark(name).test_case_names())}"
                                         for name in names))
    parser.add_argument("--option", metavar="NAME=VALUE", action="append", default=[],
                        help="a test-case option, as a study's objective.options passes it, to each test case "
                             "of the call that takes it; repeatable, numbers are read as numbers. E.g. hpo: "
                             "--option episodes=2 --option episode_steps=500; grid validation: steps; a load "
                             "profile: episode_steps; every drive test case: plant=gem (gym-electric-motor, the "
                             "reference simulator) or plant=vector (the exact plant, the default)")
    parser.add_argument("--load-profile", metavar="FILE.csv",
                        help="also run a user load profile (columns step,r_load_ohm; "
                             f"for {', '.join(n for n in names if 'profile' in get_benchmark(n).option_test_cases)})")
    parser.add_argument("--json", action="store_true", help="print the table as a JSON list of objects, one per row")
    parser.add_argument("--out", metavar="FILE.csv|FILE.md", help="also write the table to this CSV or Markdown file")
    parser.add_argument("--trace", metavar="FILE.csv",
                        help="write the time series of the run to this CSV, streamed to disk (one controller and "
                             "one test case)")
    parser.set_defaults(func=run)


def parse_options(pairs: list[str]) -> dict[str, Any]:
    """--option NAME=VALUE pairs; a value is an int, a float, or else kept as text (the test case checks it)."""
    options: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        name, text = name.strip(), text.strip()
        if not sep or not name.isidentifier():
            raise InputError(f"--option {pair!r}: expected NAME=VALUE, e.g. episodes=2")
        if name in options:
            raise InputError(f"--option {name} is given twice")
        options[name] = number_or_text(text)
    return options


def number_or_text(text: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def run(args: argparse.Namespace) -> int:
    import contextlib
    import json
    import sys

    import pandas as pd

    from hpo.common.atomic import check_output_file, write_atomic
    from reports.tables import markdown_table

    # every check before the first run, so bad input never throws finished runs away
    options = parse_options(args.option)
    trace_path = args.trace and check_output_file("--trace", args.trace, (".csv",))
    out_path = args.out and check_output_file("--out", args.out, (".csv", ".md"))
    benchmark, controllers = load_controllers(args)
    cases = make_test_cases(benchmark, args.testcase or ([] if args.load_profile else ["steady-state"]),
                            options, args.load_profile)
    if trace_path and len(controllers) * len(cases) > 1:
        raise InputError(f"--trace: one controller and one test case per trace; this call has {len(controllers)} "
                         f"controller(s) and {len(cases)} test case(s)")

    with contextlib.ExitStack() as stack:
        # the output files are opened (created beside their targets) now: a read-only place fails here
        trace = out = None
        if trace_path:
            from envs.testcases import TraceCsv
            trace = TraceCsv(stack.enter_context(open(stack.enter_context(write_atomic(trace_path, "--trace")),
                                                      "w", newline="")))
        if out_path:
            out = stack.enter_context(open(stack.enter_context(write_atomic(out_path, "--out")), "w", newline=""))
        rows = [{"controller": label, "benchmark": benchmark.name,
                 **case.run(controller, trace=trace or False, progress=True).summary()}
                for label, controller in controllers for case in cases]
        table = pd.DataFrame(rows)
        if out is not None:
            out.write(table.to_csv(index=False) if out_path.suffix.lower() == ".csv"
                      else markdown_table(table, index=False) + "\n")
    sys.stdout.write((json.dumps(rows) if args.json else markdown_table(table, index=False)) + "\n")
    return 0


def make_test_cases(benchmark, names: list[str], options: dict[str, Any], load_profile: str | None) -> list:
    """The named test cases (and the load profile's), each built with the options it takes; an
    option no test case of the call takes is refused."""
    requests = [(name, {}) for name in names]
    if load_profile:
        if "profile" not in benchmark.option_test_cases:
            raise InputError(f"--load-profile: the {benchmark.name} benchmark has no load-profile test case")
        requests.append(("profile", {"path": load_profile}))
    taken = {name: benchmark.test_case_options(name) for name, _ in requests}
    for option in options:
        if not any(option in names_taken for names_taken in taken.values()):
            offered = "; ".join(f"{name}: {', '.join(o for o in names_taken if o != 'path') or 'none'}"
                                for name, names_taken in taken.items())
            raise InputError(f"--option {option}: no test case of this call takes it ({offered})")
    return [benchmark.test_case(name, **fixed, **{k: v for k, v in options.items() if k in taken[name]})
            for name, fixed in requests]


def load_controllers(args: argparse.Namespace):
    """The benchmark of the call and its controllers as (label, controller) pairs: the agents in the
    order given, then the PI (alone when no agent is given)."""
    controllers = []
    benchmark = args.benchmark
    if args.agent:
        from hpo.agents.evaluation import load_agent

        for run_dir in args.agent:
            agent = load_agent(run_dir)
            benchmark = benchmark or agent.benchmark
            if agent.benchmark != benchmark:
                raise InputError(f"--agent {run_dir}: a {agent.benchmark} agent; this call evaluates {benchmark} "
                                 "(one table, one benchmark)")
            controllers.append((f"{agent.record.method} {run_dir}", agent.controller()))
    benchmark = get_benchmark(benchmark or benchmark_names()[0])
    if args.controller == "pi" or not args.agent:
        controllers.append(("pi", benchmark.baseline()))
    return benchmark, controllers
