"""`sec-hpo`: one CLI, a subcommand per job. Each command module of hpo/cli/ parses its options
(`register(subparsers)`) and calls the library; it imports the library (torch, SB3, optuna) in its
handler, so `--help` stays fast.

Bad input (InputError, a missing file, malformed YAML) becomes one line on stderr and exit code 2;
a warning is one line too.
"""
from __future__ import annotations

import argparse
import errno
import os
import re
import signal
import sys
import warnings

from envs.errors import InputError
from hpo.cli import demo, evaluate, paper, report, storage, study, sweep, train

WORD_MAX = 200          # longest word (a value, a path) an error line shows in full
LINE_MAX = 1000         # longest error line

# the command modules, in the order `sec-hpo --help` lists them
COMMANDS = (train, evaluate, study, sweep, report, paper, storage, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sec-hpo",
        description="Steady-state error compensation (SEC) for RL control: the grid and drive benchmarks, "
                    "agent training and evaluation, Optuna HPO studies. Run `sec-hpo COMMAND --help` for details.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(subparsers)
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"sec-hpo: warning: {message}", file=sys.stderr)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("sec-hpo")
    except PackageNotFoundError:
        return "unknown (not installed)"


def shorten(message: str) -> str:
    """`message` on one line, every word longer than WORD_MAX cut in the middle, at most LINE_MAX
    characters: a value read from a file can be megabytes long."""
    def cut(match: re.Match) -> str:
        word = match.group(0)
        return f"{word[:WORD_MAX // 2]}...[{len(word)} characters]...{word[-20:]}"
    message = re.sub(rf"\S{{{WORD_MAX + 1},}}", cut, " ".join(message.split()))
    return message if len(message) <= LINE_MAX else f"{message[:LINE_MAX - 40]}...[{len(message)} characters]"


def error(message: str) -> None:
    """The one error line of the CLI."""
    print(f"sec-hpo: error: {shorten(message)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            code = int(args.func(args) or 0)
            sys.stdout.flush()     # here, not at exit: a full disk or a closed pipe is reported below
            return code
    except InputError as exc:
        error(str(exc))
        return 2
    except FileNotFoundError as exc:
        error(f"{exc.filename or exc}: no such file")
        return 2
    except BrokenPipeError:
        # `sec-hpo study list | head`: the reader is gone; say nothing more and exit as a shell would
        _silence_stdout()
        return 128 + signal.SIGPIPE.value
    except OSError as exc:      # after FileNotFoundError, an OSError too
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EIO) or exc.filename is not None:
            raise
        _silence_stdout()
        error(f"cannot write the output: {exc.strerror}")
        return 1
    except FloatingPointError as exc:
        # a controller or agent that diverges is not bad input, but it is one line, not a traceback
        error(f"diverged: {exc}")
        return 1
    except KeyboardInterrupt:
        print("sec-hpo: interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's flush at exit does not fail once more."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
