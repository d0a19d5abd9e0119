"""`sec-hpo demo`: the main job end to end at a small budget (hpo.pipelines.demo)."""
from __future__ import annotations

import argparse
from pathlib import Path

from hpo.cli.options import HelpFormatter

DESCRIPTION = "Run the main job end to end at a small budget, on SQLite, in one folder."


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the main job end to end at a small budget and print where the results are",
        description=DESCRIPTION + " Steps: PI baselines, a tiny HPO study with 2 workers, "
                    "a seed sweep of its best configuration (SEC-DDPG and DDPG, 3 fresh seeds each), the report.",
        formatter_class=HelpFormatter)
    parser.add_argument("--out", default="results/demo", help="folder for everything the demo writes")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hpo.pipelines import demo

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demo.run(out)
    return 0
