"""SEC-DDPG vs DDPG trained with either engine (issue 12's experiments): train K seeds of the
small-budget run files (studies/runs/small_grid_{sec,ddpg}.yaml: the paper's configuration with
a 2 x 64 critic) at a chosen budget, score every agent on the grid test cases, then compare.

    python -m bench.engine_experiment train --method sec-ddpg --engine batched --steps 500000 --seeds 0-7 --out DIR
    python -m bench.engine_experiment train --method ddpg --engine sb3 --steps 20000 --seeds 0-7 --out DIR
    python -m bench.engine_experiment report DIR

`train` keeps one run directory per seed under DIR/<engine>-N<steps>/ (batched: one batch of all
seeds, hpo.agents.batched.train_batched; sb3: one seed after the other, hpo.agents.training.train) and appends
one row per scored agent to DIR/results.csv. `report` prints, per budget, engine and method, the
median, IQM (scipy.stats.trim_mean 0.25) and the per-seed values of each metric, SEC's change of
the median against DDPG, and where both engines trained a method at one budget, the Mann-Whitney
U p-value of their distributions (same algorithm: they should agree).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from bench.sec_vs_ddpg import RUN_FILES

TEST_CASES = ("steady-state", "validation")
METRICS = ("mean_reward", "mean_reward_noise_free", "rms_error")


def train(method: str, engine: str, steps: int, seeds: list[int], out: Path) -> None:
    from hpo.agents.batched import training as batched_training
    from hpo.agents.evaluation import evaluate_model, load_agent
    from hpo.agents.rundir import run_id
    from hpo.agents.runfile import read_run_file
    from hpo.agents.training import train as train_sb3

    spec = read_run_file(RUN_FILES[method], steps=steps)
    folder = out / f"{engine}-N{steps}"
    start = time.perf_counter()
    if engine == "batched":
        paths = batched_training.train_batched(spec, seeds, folder, progress=True)
    else:
        paths = []
        for seed in seeds:
            paths.append(folder / run_id(spec, seed))
            train_sb3(spec, seed=seed, out_dir=paths[-1], progress=True, resume=True)
    train_s = time.perf_counter() - start
    for path in paths:
        agent = load_agent(path)
        row = {"engine": engine, "method": method, "steps": steps, "seed": agent.record.seed,
               "train_s_all_seeds": round(train_s, 1), "run_dir": str(path)}
        for case in TEST_CASES:
            result = evaluate_model(agent.model, agent.record, case)
            for metric in METRICS:
                row[f"{case}:{metric}"] = getattr(result, metric)
        results = out / "results.csv"
        pd.DataFrame([row]).to_csv(results, mode="a", header=not results.exists(), index=False)
        print({key: value for key, value in row.items() if key != "run_dir"}, flush=True)


def report(out: Path) -> None:
    results = pd.read_csv(out / "results.csv").drop_duplicates(["engine", "method", "steps", "seed"], keep="last")
    for steps, at_budget in results.groupby("steps"):
        print(f"\n## {steps} env steps per agent")
        for case in TEST_CASES:
            for metric in METRICS:
                column = f"{case}:{metric}"
                print(f"\n{column}:")
                medians = {}
                for (engine, method), group in at_budget.groupby(["engine", "method"]):
                    values = group.sort_values("seed")[column].to_numpy()
                    medians[engine, method] = float(np.median(values))
                    print(f"  {engine:<8} {method:<9} n={len(values)} median {np.median(values):.5f}  "
                          f"IQM {stats.trim_mean(values, 0.25):.5f}  values {', '.join(f'{v:.5f}' for v in values)}")
                for engine in sorted(at_budget["engine"].unique()):
                    if (engine, "sec-ddpg") in medians and (engine, "ddpg") in medians:
                        change = 100 * (medians[engine, "sec-ddpg"] / medians[engine, "ddpg"] - 1)
                        print(f"  {engine}: SEC changes the median by {change:+.1f} % against DDPG")
                for method in sorted(at_budget["method"].unique()):
                    pair = [at_budget[(at_budget["engine"] == e) & (at_budget["method"] == method)][column]
                            for e in ("sb3", "batched")]
                    if all(len(values) for values in pair):
                        p = stats.mannwhitneyu(*pair, alternative="two-sided").pvalue
                        # the same seed under both engines: how far apart the float32 round-off took them
                        paired = pd.concat([values.set_axis(at_budget.loc[values.index, "seed"]) for values in pair],
                                           axis=1, join="inner")
                        gap = (paired.iloc[:, 0] - paired.iloc[:, 1]).abs().max()
                        print(f"  {method}: sb3 vs batched, Mann-Whitney U p = {p:.3f}; same seed under both: "
                              f"largest difference {gap:.3g} over {len(paired)} seeds")


def main(argv: list[str] | None = None) -> None:
    from hpo.agents.schema import parse_seeds

    parser = argparse.ArgumentParser(prog="python -m bench.engine_experiment", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("train", help="train and score the seeds of one method with one engine")
    run.add_argument("--method", choices=sorted(RUN_FILES), required=True)
    run.add_argument("--engine", choices=("sb3", "batched"), required=True)
    run.add_argument("--steps", type=int, required=True, help="training budget per agent")
    run.add_argument("--seeds", default="0-7", help="e.g. 0-7")
    run.add_argument("--out", type=Path, required=True)
    show = commands.add_parser("report", help="medians, IQMs, per-seed values, engine agreement")
    show.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    if args.command == "train":
        args.out.mkdir(parents=True, exist_ok=True)
        train(args.method, args.engine, args.steps, parse_seeds(args.seeds), args.out)
    else:
        report(args.out)


if __name__ == "__main__":
    main()
