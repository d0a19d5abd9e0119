"""`sec-hpo`: one CLI, a subcommand per job. Each command module exposes `register(subparsers)`
and keeps heavy imports (torch, SB3, optuna) inside its handler so `--help` stays fast.

Bad input (InputError, a missing file, malformed YAML) becomes one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from envs.errors import InputError

# command modules, in the order `sec-hpo --help` lists them
COMMANDS = ("hpo.train_cmd", "hpo.evaluate_cmd", "hpo.study_cmd", "hpo.sweep_cmd", "hpo.report_cmd", "hpo.demo_cmd")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sec-hpo",
        description="Steady-state error compensation (SEC) for RL control: the grid and drive benchmarks, "
                    "agent training and evaluation, Optuna HPO studies. Run `sec-hpo COMMAND --help` for details.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        importlib.import_module(module).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"sec-hpo: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"sec-hpo: error: {exc.filename or exc}: no such file", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sec-hpo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
