"""`sec-hpo report`: the figures, tables and index.html of a stored sweep (reports.report)."""
from __future__ import annotations

import argparse
from pathlib import Path

from hpo.cli.options import HelpFormatter, add_storage_option

BANDS = ("std", "sem", "bootstrap")  # reports.curves.BANDS, without importing matplotlib for --help


def register(subparsers) -> None:
    report = subparsers.add_parser(
        "report", help="the figures, tables and index.html of a stored sweep (and study)",
        description="Write the report of sweep --sweep into --out: learning curves, box plots, result tables, the "
                    "best agents re-evaluated from their saved models (steady-state blocks, time series), study "
                    "figures with --study, a reproducibility card and index.html (viewable offline).",
        formatter_class=HelpFormatter)
    report.add_argument("--sweep", required=True, metavar="NAME", help="sweep name")
    report.add_argument("--study", metavar="NAME", help="HPO study whose figures to add")
    report.add_argument("--out", required=True, metavar="DIR", help="report folder (index.html)")
    report.add_argument("--band", default="std", choices=BANDS,
                        help="learning-curve band: standard deviation, standard error or bootstrap 95 %% CI")
    report.add_argument("--failure-factor", type=float, default=2.0, metavar="F",
                        help="a seed fails when its error is more than F times the PI's")
    add_storage_option(report)
    report.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    from reports.report import build_report

    index = build_report(args.sweep, Path(args.out), storage_url=args.storage, study_name=args.study,
                         band=args.band, failure_factor=args.failure_factor)
    print(index)
    return 0
