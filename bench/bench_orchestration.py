"""Per-trial orchestration overhead of the study engine (storage + processes) against trial time.

Runs the grid PI study (no training) on a fresh SQLite file with W worker processes, once with a
near-empty objective (one 10-step episode: the trial is almost all overhead) and once with the
real objective at 10 HPO episodes, and splits each trial's wall time into
    objective     the objective function itself (user attr objective_s)
    in-trial      the trial's storage time around it: holder attrs, seed, heartbeat, tell
    between       one trial's end to the same worker's next start: stale reaping, budget count, ask
                  (the sampler's suggestion included)
and reports the once-per-launch cost of starting and ending the worker processes.

    python -m bench.bench_orchestration [--trials 40] [--workers 2]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from pathlib import Path

import optuna
import pandas as pd
import yaml

from hpo.studies import engine as study_engine
from hpo.studies import results as study_results

SEARCH = {"voltage_kp": {"low": 0.0, "high": 0.5}, "voltage_ki": {"low": 1.0, "high": 2000.0, "log": True},
          "current_kp": {"low": 1e-3, "high": 0.3, "log": True}, "current_ki": {"low": 0.1, "high": 1000.0,
                                                                                "log": True}}
CASES = {"near-empty objective (1 x 10 steps)": {"episodes": 1, "episode_steps": 10},
         "HPO objective, 10 episodes x 1000 steps": {"episodes": 10, "episode_steps": 1000}}


@contextlib.contextmanager
def _quiet():
    """Silence this process and the workers it spawns (they write to the inherited stdout)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)


def measure(options: dict[str, int], trials: int, workers: int, folder: Path,
            url: str | None = None) -> dict[str, float]:
    """Per-trial times (module docstring) of the PI study on storage `url` (default: SQLite in `folder`)."""
    definition = {"benchmark": "grid", "method": "pi", "trials": trials, "workers": workers, "search": SEARCH,
                  "objective": {"options": options}}
    path = folder / f"bench_{options['episodes']}_{options['episode_steps']}.yaml"
    path.write_text(yaml.safe_dump(definition))
    url = url or f"sqlite:///{folder / 'bench.db'}"
    start = pd.Timestamp.now()
    with _quiet():
        study_engine.launch(path, storage_url=url)
    end = pd.Timestamp.now()
    frame = study_results.trials_frame(path.stem, storage_url=url)
    frame = frame[frame["state"] == "COMPLETE"].sort_values("datetime_start")
    objective = frame["attr_objective_s"]
    in_trial = frame["duration_s"] - objective
    gaps = []
    for _, rows in frame.groupby("attr_worker"):
        gaps += list((rows["datetime_start"].iloc[1:].to_numpy() - rows["datetime_complete"].iloc[:-1].to_numpy())
                     / pd.Timedelta(seconds=1))
    pool_start = (frame["datetime_start"].min() - start).total_seconds()
    pool_end = (end - frame["datetime_complete"].max()).total_seconds()
    return {"objective_s": objective.mean(), "in_trial_s": in_trial.mean(),
            "between_s": sum(gaps) / max(len(gaps), 1), "pool_start_s": pool_start, "pool_end_s": pool_end}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        for label, options in CASES.items():
            rows[label] = measure(options, args.trials, args.workers, Path(folder))
    print(f"study engine overhead per trial, SQLite, {args.workers} worker processes, {args.trials} trials\n")
    print(f"{'case':<42} {'objective':>10} {'in-trial':>9} {'between':>8} {'per trial':>10}")
    for label, r in rows.items():
        engine = r["in_trial_s"] + r["between_s"]
        print(f"{label:<42} {r['objective_s'] * 1e3:8.1f}ms {r['in_trial_s'] * 1e3:7.1f}ms "
              f"{r['between_s'] * 1e3:6.1f}ms {engine * 1e3:8.1f}ms  ({engine / (engine + r['objective_s']):.1%} of "
              f"the trial)")
    starts = [r["pool_start_s"] for r in rows.values()]
    ends = [r["pool_end_s"] for r in rows.values()]
    engine = sum(r["in_trial_s"] + r["between_s"] for r in rows.values()) / len(rows)
    print(f"\nonce per launch: worker start {min(starts):.1f}-{max(starts):.1f} s (spawn, imports, storage), "
          f"end {min(ends):.1f}-{max(ends):.1f} s")
    for label, trial_s in (("the full HPO set (PI)", 7.0), ("a 1-minute agent trial", 60.0),
                           ("the paper's agent trial (2.8 h)", 2.8 * 3600)):
        print(f"engine share for {label}: {engine / (engine + trial_s):.3%}")

if __name__ == "__main__":
    main()
