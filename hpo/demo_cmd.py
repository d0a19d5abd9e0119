"""`sec-hpo demo`: the main job end to end at a small budget, on SQLite, in one folder."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the main job end to end at a small budget and print where the results are",
        description="Evaluates the PI baselines on every grid test case and writes the results table.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", default="results/demo", help="folder for everything the demo writes")
    parser.set_defaults(func=run)


def pi_baseline_table(out: Path) -> Path:
    import pandas as pd
    from tqdm import tqdm

    from envs.pi import GridCascadePI
    from envs.testcases import get_test_case
    from reports.tables import write_table

    rows = []
    names = ["steady-state", "load-steps", "validation", "hpo"]
    for name in tqdm(names, desc="grid PI test cases", unit="case"):
        rows.append(get_test_case("grid", name).run(GridCascadePI()).summary())
    table = pd.DataFrame(rows).set_index("test_case")
    print(table.to_string(float_format=lambda v: f"{v:.5f}"))
    return write_table(table, out / "grid_pi_baseline")[1]


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = pi_baseline_table(out)
    print(f"\nresults: {out.resolve()}\n  PI baselines: {table}")
    return 0
