"""`sec-hpo storage`: work on a study database as a whole (hpo.execution.storage)."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("storage", help="copy studies between databases",
                                   description="Work on a study database as a whole.")
    commands = parser.add_subparsers(dest="storage_command", metavar="SUBCOMMAND", required=True)
    copy = commands.add_parser(
        "copy", help="copy studies from one database to another (e.g. SQLite to PostgreSQL)",
        description="Copy studies with every trial (state, values, parameters, intermediate values, user and "
                    "system attributes) and the study's attributes, e.g. from an SQLite file on a laptop to "
                    "PostgreSQL on a cluster and back. A study the destination already has is refused, and "
                    "then nothing is copied.")
    copy.add_argument("source", metavar="SRC_URL", help="database to copy from, e.g. sqlite:///sec_hpo.db")
    copy.add_argument("destination", metavar="DST_URL", help="database to copy to, e.g. postgresql://user@host/db "
                                                              "(an SQLite file is created if missing)")
    copy.add_argument("--study", action="append", default=[], metavar="NAME",
                      help="copy this study (repeatable; default: every study in SRC_URL)")
    copy.set_defaults(func=run_copy)


def run_copy(args: argparse.Namespace) -> int:
    from hpo.execution import storage
    for name, trials in storage.copy_studies(args.source, args.destination, args.study).items():
        print(f"copied study {name} ({trials} trials)")
    return 0
