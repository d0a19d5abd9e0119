"""`sec-hpo demo`: the main job end to end at a small budget, on SQLite, in one folder.

1. the PI baselines on every grid test case (the numbers the paper's PI column is compared with);
2. a tiny SEC-DDPG HPO study (studies/search/demo_grid_sec.yaml: a few trials, 2 worker processes);
3. the study's best configuration, written as a run file and trained once more from it;
4. that agent against the PI on the grid steady-state test.
A second `demo` into the same folder resumes the study instead of starting over.
"""
from __future__ import annotations

import argparse
from pathlib import Path

STUDY_FILE = Path(__file__).resolve().parents[1] / "studies" / "search" / "demo_grid_sec.yaml"
STUDY_NAME = "demo_grid_sec"


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the main job end to end at a small budget and print where the results are",
        description=__doc__.split("\n\n")[0] + " Steps: PI baselines, a tiny HPO study with 2 workers, "
                    "its best configuration trained again, that agent vs the PI.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", default="results/demo", help="folder for everything the demo writes")
    parser.set_defaults(func=run)


def pi_baseline_table(out: Path) -> Path:
    import pandas as pd
    from tqdm import tqdm

    from envs.registry import get_benchmark
    from reports.tables import write_table

    grid = get_benchmark("grid")
    rows = []
    for name in tqdm(grid.test_case_names(), desc="grid PI test cases", unit="case"):
        rows.append(grid.test_case(name).run(grid.baseline()).summary())
    table = pd.DataFrame(rows).set_index("test_case")
    print(table.to_string(float_format=lambda v: f"{v:.5f}"))
    return write_table(table, out / "grid_pi_baseline")[1]


def run_study(out: Path) -> str:
    from hpo import storage, studies

    url = f"sqlite:///{(out / 'studies.db').resolve()}"
    if storage.study_exists(url, STUDY_NAME):
        status = studies.resume(STUDY_NAME, storage_url=url)
    else:
        status = studies.launch(STUDY_FILE, name=STUDY_NAME, storage_url=url, enqueue_paper=True)
    print(status.text())
    return url


def train_best(out: Path, url: str) -> Path:
    import pandas as pd

    from envs.registry import get_benchmark
    from hpo import studies
    from hpo.evaluation import evaluate_model
    from hpo.schema import read_run_file
    from hpo.training import train
    from reports.tables import write_table

    best_file = studies.best(STUDY_NAME, out=out / "best_config.yaml", storage_url=url)
    spec = read_run_file(best_file)
    run_dir = out / "best_agent"
    result = train(spec, seed=0, out_dir=run_dir, resume=True)
    grid = get_benchmark("grid")
    case = grid.test_case("steady-state")
    rows = {f"{spec.method} (best demo trial, N = {spec.steps})": evaluate_model(result.model, spec, case),
            "PI (authors' gains)": case.run(grid.baseline())}
    table = pd.DataFrame({label: r.summary() for label, r in rows.items()}).T.drop(columns="test_case")
    print(table.to_string(float_format=lambda v: f"{v:.5f}"))
    return write_table(table, out / "grid_steady_state_agent_vs_pi")[1]


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("== 1/3 PI baselines on the grid test cases")
    pi_table = pi_baseline_table(out)
    print("\n== 2/3 tiny SEC-DDPG HPO study (2 worker processes, SQLite)")
    url = run_study(out)
    print("\n== 3/3 best configuration trained again, against the PI on the steady-state test")
    comparison = train_best(out, url)
    print(f"\nresults in {out.resolve()}:\n"
          f"  PI baselines:          {pi_table}\n"
          f"  study database:        {url}   (sec-hpo study status {STUDY_NAME} --storage {url};"
          f" optuna-dashboard {url})\n"
          f"  best configuration:    {out / 'best_config.yaml'}\n"
          f"  trained best agent:    {out / 'best_agent'} (model.zip, curve.csv, config.json)\n"
          f"  agent vs PI:           {comparison}\n"
          "The budget is tiny: the agent's numbers show the machinery, not the method.")
    return 0
