"""What the report reads of one sweep (`SweepView`) and the names every part of the report shares:
the per-seed table, the metric names, file stems and units."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from hpo.sweeps.cells import Variant
from reports import tables

STEADY_STATE = "steady-state"
SEC, DDPG = "sec-ddpg", "ddpg"
REWARDS = ("mean_reward", "mean_reward_noise_free")
TUNED = "tuned"     # the label of each method's best tuned variant, compared side by side


@dataclass
class SweepView:
    """What the report reads of one sweep: its definition, per-seed results and the baseline."""

    name: str
    benchmark: Any                       # envs.benchmark.Benchmark
    problem: Any                         # hpo.sweeps.problem.SweepProblem
    cells: pd.DataFrame                  # hpo.sweeps.results(...).cells
    baseline: dict[str, dict[str, Any]]
    per_seed: pd.DataFrame               # one row per cell and test case (per_seed_results)

    @property
    def test_cases(self) -> list[str]:
        return list(self.problem.test_cases)

    @property
    def methods(self) -> list[str]:
        return list(self.problem.methods)

    @property
    def selection_case(self) -> str:
        preferred = tables.PAPER_SELECTION_CASE.get(self.benchmark.name)
        return preferred if preferred in self.problem.test_cases else self.problem.primary_test_case

    def rewards(self, case: str) -> list[str]:
        """The reward metrics worth showing on `case`: the noise-free one only where the test case
        has measurement noise (the PI's two rewards differ), e.g. not on the noise-free drive."""
        pi = self.baseline.get(case, {})
        noisy = pi.get("mean_reward") != pi.get("mean_reward_noise_free")
        return list(REWARDS) if noisy else [REWARDS[0]]

    def pi(self, metric: str) -> dict[str, float]:
        return {case: float(v[metric]) for case, v in self.baseline.items() if metric in v}


def variant_view(view: SweepView, label: str) -> SweepView:
    """The view of one variant with only the methods it has (a study's variant has its study's)."""
    variant = next(v for v in view.problem.variants if v.label == label)
    methods = tuple(m for m in view.problem.methods if m in variant.configs)
    return dataclasses.replace(view, problem=dataclasses.replace(view.problem, methods=methods))


def tuned_view(view: SweepView) -> SweepView | None:
    """Each method's best tuned variant as one variant, `TUNED`, so its methods compare side by side.

    A sweep of `study:A#K+study:B#K` re-validates the K best trials of one study per method; each
    method's first variant is its study's best trial by tuning score (chosen before any test seed
    ran). None unless the sweep has such variants for two methods or more.
    """
    best: dict[str, Variant] = {}
    for variant in view.problem.variants:
        if variant.tuning_value is None or len(variant.configs) != 1:
            return None
        best.setdefault(next(iter(variant.configs)), variant)
    if len(best) < 2:
        return None
    labels = {variant.label for variant in best.values()}

    def chosen(frame: pd.DataFrame) -> pd.DataFrame:
        return frame[frame["config"].isin(labels)].assign(config=TUNED)

    joined = Variant(TUNED, {method: variant.configs[method] for method, variant in best.items()})
    problem = dataclasses.replace(view.problem, variants=(joined,), methods=tuple(best))
    return SweepView(view.name, view.benchmark, problem, chosen(view.cells), view.baseline, chosen(view.per_seed))


def metric_names(benchmark) -> list[str]:
    return [*REWARDS, "rms_error", *(f"offset_{signal.name}" for signal in benchmark.tracked_signals)]


def per_seed_results(cells: pd.DataFrame, test_cases, metrics) -> pd.DataFrame:
    """Columns config, method, seed, state, test_case and one per metric: one row per cell and
    test case, NaN where the cell is not done (the form reports.tables and reports.boxplots read)."""
    rows = []
    for cell in cells.to_dict("records"):
        for case in test_cases:
            row = {key: cell[key] for key in ("config", "method", "seed", "state")} | {"test_case": case}
            for metric in metrics:
                value = cell.get(f"{case}:{metric}") if cell["state"] == "done" else None
                row[metric] = np.nan if value is None else float(value)
            rows.append(row)
    columns = ["config", "method", "seed", "state", "test_case", *metrics]
    return pd.DataFrame(rows, columns=columns)


def stem(view: SweepView, label: str, name: str) -> str:
    """File stem of a figure or table; prefixed by the configuration where the sweep has several."""
    return name if len(view.problem.variants) == 1 else f"{label}/{name}"


def unit(view: SweepView) -> str:
    return ", ".join(sorted({signal.unit for signal in view.benchmark.tracked_signals}))
