"""`sec-hpo demo`: the main job end to end at a small budget, on SQLite, in one folder.

1. the PI baselines on the grid test cases the sweep scores (steady-state, load-steps; the long
   validation and HPO cases took about a third of the demo: `sec-hpo evaluate --controller pi
   --testcase validation` runs them);
2. a tiny SEC-DDPG HPO study (studies/search/demo_grid_sec.yaml: a few trials, 2 worker processes);
3. its best configuration as a run file, then a seed sweep of it: SEC-DDPG and DDPG on 3 fresh
   seeds each (not the seeds the study tuned on), every agent on the steady-state and load-steps
   test cases;
4. the report of that sweep and the study: figures, tables, index.html.
A second `demo` into the same folder resumes the study and the sweep instead of starting over.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd
from tqdm import tqdm

from envs.registry import get_benchmark
from hpo.common.experiments import experiment_file
from hpo.execution import storage
from hpo.studies import engine as study_engine
from hpo.studies import results as study_results
from hpo.sweeps import engine as sweep_engine
from reports.report import build_report
from reports.tables import write_table

STUDY_FILE = experiment_file("search", "demo_grid_sec.yaml")
STUDY_NAME = "demo_grid_sec"
SWEEP_NAME = "demo_sweep"
SWEEP_SEEDS = "100-102"         # the study's trials used seeds 0, 1, 2, ...
# the short test cases: a cell of 2000 training steps spent ~95 % of its time scoring the
# validation and HPO cases (1e5 steps each); `sec-hpo paper --scale small` scores every case
SWEEP_TEST_CASES = ["steady-state", "load-steps"]


def pi_baseline_table(out: Path) -> Path:
    grid = get_benchmark("grid")
    rows = []
    for name in tqdm(SWEEP_TEST_CASES, desc="grid PI test cases", unit="case"):
        rows.append(grid.test_case(name).run(grid.baseline()).summary())
    table = pd.DataFrame(rows).set_index("test_case")
    print(table.to_string(float_format=lambda v: f"{v:.5f}", na_rep="n/a"))
    return write_table(table, out / "grid_pi_baseline")[1]


def run_study(out: Path) -> str:
    url = f"sqlite:///{(out / 'studies.db').resolve()}"
    if storage.study_exists(url, STUDY_NAME):
        status = study_engine.resume(STUDY_NAME, storage_url=url)
    else:
        status = study_engine.launch(STUDY_FILE, name=STUDY_NAME, storage_url=url, enqueue_paper=True)
    print(status.text())
    return url


def run_sweep(out: Path, url: str) -> None:
    status = sweep_engine.run(source=f"study:{STUDY_NAME}#1", methods=["sec-ddpg", "ddpg"], seeds=SWEEP_SEEDS,
                              workers=2, name=SWEEP_NAME, storage_url=url, root=out / "sweep",
                              test_cases=SWEEP_TEST_CASES)
    print(status.text())


def run(out: Path) -> Path:
    """The whole demo into `out`; the report's index.html."""
    out.mkdir(parents=True, exist_ok=True)
    print(f"== 1/4 PI baselines on the grid test cases {', '.join(SWEEP_TEST_CASES)}")
    pi_table = pi_baseline_table(out)
    print("\n== 2/4 tiny SEC-DDPG HPO study (2 worker processes, SQLite)")
    url = run_study(out)
    best_file = study_results.best(STUDY_NAME, out=out / "best_config.yaml", storage_url=url)
    print(f"\n== 3/4 seed sweep of the best configuration ({best_file}): SEC-DDPG and DDPG, seeds {SWEEP_SEEDS}, "
          f"test cases {', '.join(SWEEP_TEST_CASES)}")
    run_sweep(out, url)
    print("\n== 4/4 report")
    index = build_report(SWEEP_NAME, out / "report", storage_url=url, study_name=STUDY_NAME)
    print(f"\nresults in {out.resolve()}:\n"
          f"  PI baselines:          {pi_table}\n"
          f"  study and sweep:       {url}   (sec-hpo study status {STUDY_NAME} --storage {url};"
          f" sec-hpo sweep status {SWEEP_NAME} --storage {url})\n"
          f"  best configuration:    {best_file}\n"
          f"  sweep run directories: {out / 'sweep'}\n"
          f"  report:                {index.resolve()}\n"
          "The budget is tiny: the agents' numbers show the machinery, not the method.")
    return index
