"""`sec-hpo paper`: the paper's comparison end to end at a scale (hpo.pipelines.paper)."""
from __future__ import annotations

import argparse
from pathlib import Path

from hpo.agents.schema import POPULATION_ENGINES
from hpo.cli.options import HelpFormatter, add_device_option, device
from hpo.cli.running import log_setup
from hpo.common.experiments import experiments_dir


def register(subparsers) -> None:
    paper = subparsers.add_parser(
        "paper", help="the paper's comparison end to end: PI baselines, a SEC-DDPG/DDPG sweep, the report",
        description="Per benchmark: the PI baselines, a seed sweep of SEC-DDPG and DDPG from the scale's "
                    "configuration (studies/paper/SCALE.yaml) and its report in OUT/BENCHMARK/index.html. "
                    "Resumable: a second call continues the sweeps. demo: minutes; small: about an hour per "
                    "benchmark on 2 cores; paper: the paper's budget, for a cluster.",
        formatter_class=HelpFormatter)
    shipped = ", ".join(sorted(path.stem for path in (experiments_dir() / "paper").glob("*.yaml")))
    paper.add_argument("--scale", required=True, metavar="NAME|FILE.yaml",
                       help=f"a shipped scale (studies/paper/NAME.yaml: {shipped}) or a scale file of that format")
    paper.add_argument("--benchmark", default="grid", choices=("grid", "drive", "both"), help="benchmark(s)")
    paper.add_argument("--out", required=True, metavar="DIR", help="folder for the database, runs and reports")
    paper.add_argument("--workers", type=int, metavar="W", help="worker processes (default: the scale's)")
    paper.add_argument("--trials", type=int, metavar="N", help="with a scale that tunes (equal): finished trials "
                       "per study, the same for every method (default: each study file's own); a second call "
                       "with a larger N continues the studies")
    paper.add_argument("--engine", choices=POPULATION_ENGINES, help="the sweeps' training engine: sb3, batched ("
                       "up to --batch-size seeds of a method as one batch) or population (up to --batch-size "
                       "cells of any methods as one population), see `sweep run --help`; default: as stored, a "
                       "new sweep sb3")
    paper.add_argument("--batch-size", type=int, metavar="K", help="with --engine batched or population: cells per "
                       "batch at most (default 8)")
    add_device_option(paper)
    paper.add_argument("--storage", metavar="URL", help="database URL (default: sqlite:///OUT/sec_hpo.db)")
    paper.add_argument("--no-progress", action="store_true", help="no progress bar")
    paper.set_defaults(func=run_paper)


def run_paper(args: argparse.Namespace) -> int:
    from hpo.pipelines import paper

    workers_device = device(args)
    log_setup()
    benchmarks = ["grid", "drive"] if args.benchmark == "both" else [args.benchmark]
    reports = paper.reproduce(args.scale, benchmarks, Path(args.out), workers=args.workers,
                              storage_url=args.storage, progress=not args.no_progress, engine=args.engine,
                              batch_size=args.batch_size, device=workers_device, trials=args.trials)
    print("\n".join(f"{benchmark} report: {index}" for benchmark, index in reports.items()))
    return 0
