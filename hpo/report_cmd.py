"""`sec-hpo report` (the report of a stored sweep, reports.report) and `sec-hpo paper` (the
paper's comparison end to end at a scale, hpo.paper)."""
from __future__ import annotations

import argparse
from pathlib import Path

from hpo.schema import ENGINES
from hpo.study_cmd import STORAGE_HELP, add_device_option

BANDS = ("std", "sem", "bootstrap")  # reports.curves.BANDS, without importing matplotlib for --help
SCALES = ("demo", "small", "paper")  # the files of studies/paper/ (hpo.paper checks them)


def register(subparsers) -> None:
    report = subparsers.add_parser(
        "report", help="the figures, tables and index.html of a stored sweep (and study)",
        description="Write the report of sweep --sweep into --out: learning curves, box plots, result tables, the "
                    "best agents re-evaluated from their saved models (steady-state blocks, time series), study "
                    "figures with --study, a reproducibility card and index.html (viewable offline).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    report.add_argument("--sweep", required=True, metavar="NAME", help="sweep name")
    report.add_argument("--study", metavar="NAME", help="HPO study whose figures to add")
    report.add_argument("--out", required=True, metavar="DIR", help="report folder (index.html)")
    report.add_argument("--band", default="std", choices=BANDS,
                        help="learning-curve band: standard deviation, standard error or bootstrap 95 %% CI")
    report.add_argument("--failure-factor", type=float, default=2.0, metavar="F",
                        help="a seed fails when its error is more than F times the PI's")
    report.add_argument("--storage", metavar="URL", help=STORAGE_HELP)
    report.set_defaults(func=run_report)

    paper = subparsers.add_parser(
        "paper", help="the paper's comparison end to end: PI baselines, a SEC-DDPG/DDPG sweep, the report",
        description="Per benchmark: the PI baselines, a seed sweep of SEC-DDPG and DDPG from the scale's "
                    "configuration (studies/paper/SCALE.yaml) and its report in OUT/BENCHMARK/index.html. "
                    "Resumable: a second call continues the sweeps. demo: minutes; small: about an hour per "
                    "benchmark on 2 cores; paper: the paper's budget, for a cluster.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    paper.add_argument("--scale", required=True, choices=SCALES, help="studies/paper/SCALE.yaml")
    paper.add_argument("--benchmark", default="grid", choices=("grid", "drive", "both"), help="benchmark(s)")
    paper.add_argument("--out", required=True, metavar="DIR", help="folder for the database, runs and reports")
    paper.add_argument("--workers", type=int, metavar="W", help="worker processes (default: the scale's)")
    paper.add_argument("--engine", choices=ENGINES, help="the sweeps' training engine: sb3, or batched (grid only: "
                       "up to --batch-size seeds of a method as one batch, see `sweep run --help`); default: as "
                       "stored, a new sweep sb3")
    paper.add_argument("--batch-size", type=int, metavar="K", help="with --engine batched: seeds per batch at most "
                       "(default 8)")
    add_device_option(paper)
    paper.add_argument("--storage", metavar="URL", help="database URL (default: sqlite:///OUT/sec_hpo.db)")
    paper.add_argument("--no-progress", action="store_true", help="no progress bar")
    paper.set_defaults(func=run_paper)


def run_report(args: argparse.Namespace) -> int:
    from reports.report import build_report

    index = build_report(args.sweep, Path(args.out), storage_url=args.storage, study_name=args.study,
                         band=args.band, failure_factor=args.failure_factor)
    print(index)
    return 0


def run_paper(args: argparse.Namespace) -> int:
    from hpo import paper
    from hpo.study_cmd import _log_setup

    _log_setup()
    benchmarks = ["grid", "drive"] if args.benchmark == "both" else [args.benchmark]
    reports = paper.reproduce(args.scale, benchmarks, Path(args.out), workers=args.workers,
                              storage_url=args.storage, progress=not args.no_progress, engine=args.engine,
                              batch_size=args.batch_size)
    print("\n".join(f"{benchmark} report: {index}" for benchmark, index in reports.items()))
    return 0
