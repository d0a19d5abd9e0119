"""The paper's central claim at a small budget: SEC-DDPG vs plain DDPG on the grid steady state.

Trains K seeds of each method from the small-budget run files (studies/runs/small_grid_sec.yaml and
studies/runs/small_grid_ddpg.yaml: the paper's configuration with a 2 x 64 critic), scores each agent
on the grid steady-state test case (docs/evaluation.md: 20 loads x 500 steps, skip 100, measured and
noise-free), and prints every value with the medians and interquartile means. Small budgets give
bimodal SEC results (docs/evaluation.md, cost), hence several seeds and robust aggregates.

Agents are kept under --out (one run directory per method and seed); a rerun resumes unfinished
runs and only re-scores finished ones.

    python -m bench.sec_vs_ddpg --seeds 5 --steps 20000 --workers 2
"""
from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import pandas as pd

STUDIES = Path(__file__).resolve().parents[1] / "studies" / "runs"
RUN_FILES = {"sec-ddpg": STUDIES / "small_grid_sec.yaml", "ddpg": STUDIES / "small_grid_ddpg.yaml"}


def train_and_score(method: str, seed: int, steps: int | None, out: Path) -> dict:
    from hpo.agents.evaluation import evaluate_model
    from hpo.agents.rundir import run_id
    from hpo.agents.runfile import read_run_file
    from hpo.agents.training import train

    spec = read_run_file(RUN_FILES[method], steps=steps)
    run_dir = out / f"N{spec.steps}" / run_id(spec, seed)
    start = time.perf_counter()
    result = train(spec, seed=seed, out_dir=run_dir, progress=False, resume=True)
    train_s = time.perf_counter() - start
    score = evaluate_model(result.model, spec, "steady-state")
    return {"method": method, "seed": seed, "steps": spec.steps, "steady_state": score.mean_reward,
            "steady_state_noise_free": score.mean_reward_noise_free, "train_s": round(train_s, 1),
            "run_dir": str(run_dir)}


def interquartile_mean(values: np.ndarray) -> float:
    """Mean of the middle 50 % (IQM): robust to the failed seeds of a bimodal result."""
    values = np.sort(values)
    cut = len(values) // 4
    return float(values[cut: len(values) - cut].mean())


def report(results: pd.DataFrame) -> None:
    for metric in ("steady_state", "steady_state_noise_free"):
        print(f"\n{metric} (mean per-step task reward, higher is better):")
        medians = {}
        for method, group in results.groupby("method", sort=False):
            values = group.sort_values("seed")[metric].to_numpy()
            medians[method] = float(np.median(values))
            print(f"  {method:<9} median {medians[method]:.5f}  IQM {interquartile_mean(values):.5f}  "
                  f"mean {values.mean():.5f}  values {', '.join(f'{v:.5f}' for v in values)}")
        if {"sec-ddpg", "ddpg"} <= set(medians):
            cut = 1 - medians["sec-ddpg"] / medians["ddpg"]
            print(f"  SEC changes the median error by {-100 * cut:+.1f} % (paper: -52 % on the grid)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.sec_vs_ddpg", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds per method (0 .. K-1 from --first-seed)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, help="training budget N (default: the run files', 5e4)")
    parser.add_argument("--workers", type=int, default=2, help="parallel training processes")
    parser.add_argument("--out", type=Path, default=Path("runs/sec_vs_ddpg"), help="where the agents are kept")
    args = parser.parse_args(argv)

    jobs = [(method, seed) for seed in range(args.first_seed, args.first_seed + args.seeds) for method in RUN_FILES]
    rows = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(train_and_score, method, seed, args.steps, args.out) for method, seed in jobs]
        for future in as_completed(futures):
            row = future.result()
            rows.append(row)
            print(f"{row['method']:<9} seed {row['seed']:>3}: steady state {row['steady_state']:.5f} "
                  f"(noise-free {row['steady_state_noise_free']:.5f}), trained in {row['train_s']:.0f} s", flush=True)
    results = pd.DataFrame(rows).sort_values(["method", "seed"], ascending=[False, True])
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"results_N{results['steps'].iloc[0]}.csv"
    results.to_csv(path, index=False)
    report(results)
    print(f"\nall values: {path}")


if __name__ == "__main__":
    main()
