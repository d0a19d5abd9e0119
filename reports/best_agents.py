"""The best agent of each method and the worst SEC seed of a sweep variant, re-evaluated from their
saved models with traces (nothing is trained again): the steady-state blocks, the time series on
the benchmark's windows and the integrator states, beside the PI on the same test cases."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from reports import boxplots, page, tables, timeseries
from reports.view import DDPG, SEC, STEADY_STATE, SweepView, stem


class Reevaluations:
    """The traced runs of one report, shared by its sections: a saved model (by its run directory)
    or the PI runs a test case at most once, and a model is loaded once, however many sections
    (each method's best tuned trial, every configuration) show it."""

    PI = "PI"

    def __init__(self):
        self.agents: dict[str, Any] = {}
        self.results: dict[tuple[str, str], Any] = {}

    def agent(self, run_dir: str):
        from hpo.agents.evaluation import load_agent

        if run_dir not in self.agents:
            self.agents[run_dir] = load_agent(run_dir)
        return self.agents[run_dir]

    def run(self, benchmark, key: str, case_name: str):
        """The traced result of the PI (`key` = PI) or the agent saved in run directory `key`."""
        from hpo.agents.evaluation import evaluate_model

        if (key, case_name) not in self.results:
            case = benchmark.test_case(case_name)
            if key == self.PI:
                result = case.run(benchmark.baseline(), trace=True)
            else:
                agent = self.agents[key]
                result = evaluate_model(agent.model, agent.record, case, trace=True)
            self.results[(key, case_name)] = result
        return self.results[(key, case_name)]


class Controllers:
    """The best agent per method, the worst SEC seed and the PI of one configuration, their traced
    runs taken from (and added to) the report's `Reevaluations`."""

    def __init__(self, view: SweepView, rows: pd.DataFrame, cells: pd.DataFrame, runs: Reevaluations):
        self.view, self.rows, self.runs = view, rows, runs
        self.run_dirs: dict[str, str] = {}                     # controller label -> run directory
        self.chosen: dict[str, tuple[str, int]] = {}          # controller label -> (method, seed)
        for method, role, worst in ((SEC, "best", False), (DDPG, "best", False), (SEC, "worst", True)):
            seed = tables.best_seed(rows, method, view.selection_case, worst=worst)
            if seed is None:
                continue
            label = f"{role} {method.upper()} (seed {seed})"
            if any(chosen == (method, seed) for chosen in self.chosen.values()):
                continue  # the worst SEC seed is the best one: one SEC agent
            run_dir = str(cells.loc[(cells["method"] == method) & (cells["seed"] == seed), "run_dir"].iloc[0])
            runs.agent(run_dir)        # loaded now: an unreadable saved model is said up front
            self.run_dirs[label] = run_dir
            self.chosen[label] = (method, seed)
        self.controllers = [label for label in self.chosen if label.startswith("best")] + ["PI"]

    def worst_sec(self) -> str | None:
        return next((label for label in self.chosen if label.startswith("worst")), None) or \
            next((label for label, (method, _) in self.chosen.items() if method == SEC), None)

    def run(self, label: str, case_name: str):
        return self.runs.run(self.view.benchmark, self.run_dirs.get(label, Reevaluations.PI), case_name)

    def stored(self, label: str, case_name: str) -> float | None:
        """The sweep's stored mean reward of this controller on the case (None where not stored)."""
        if label == "PI":
            return self.view.baseline.get(case_name, {}).get("mean_reward")
        method, seed = self.chosen[label]
        rows = self.rows
        value = rows.loc[(rows["method"] == method) & (rows["seed"] == seed) & (rows["test_case"] == case_name),
                         "mean_reward"]
        return float(value.iloc[0]) if len(value) and np.isfinite(value.iloc[0]) else None


def block_means(result, metric) -> np.ndarray:
    """Per steady-state block the mean task reward, from a traced result (all episodes in turn)."""
    return np.concatenate([metric.block_means(episode["reward_task"].to_numpy())
                           for _, episode in result.trace.groupby("episode", sort=True)])


def _reproduced(controllers: Controllers, case_name: str) -> str:
    """A caption note comparing the re-evaluated mean rewards with the stored ones."""
    notes = []
    for label in controllers.controllers:
        stored = controllers.stored(label, case_name)
        again = controllers.run(label, case_name).mean_reward
        if stored is not None and not math.isclose(stored, again, rel_tol=1e-9, abs_tol=1e-12):
            notes.append(f"{label}: re-evaluated {again:.6g}, stored {stored:.6g} (differs)")
    return (" Re-evaluated from the saved models: " + "; ".join(notes) + ".") if notes else \
        " Re-evaluated from the saved models; mean rewards equal the stored ones where the sweep scored this case."


def best_agent_figures(view: SweepView, label: str, rows: pd.DataFrame, cells: pd.DataFrame,
                       out_dir: Path, runs: Reevaluations) -> list[page.Entry]:
    bench = view.benchmark
    try:
        controllers = Controllers(view, rows, cells, runs)
    except (OSError, ValueError) as exc:  # a done cell's saved model is gone or unreadable
        return [page.MissingEntry("Best agents", f"a best agent's saved model cannot be loaded: {exc}")]
    selection = f"best = highest mean_reward on {view.selection_case}"
    if not controllers.run_dirs:
        return [page.MissingEntry("Best agents", f"no finished seed of {', '.join(view.methods)} on "
                                                 f"{view.selection_case} to re-evaluate")]
    entries = []
    if STEADY_STATE in bench.test_case_names():
        case = bench.test_case(STEADY_STATE)
        blocks = {name: block_means(controllers.run(name, STEADY_STATE), case.metric)
                  for name in controllers.controllers}
        made = boxplots.steady_state_boxplot(blocks, title=f"{bench.name} steady state")
        axes = made.figure.axes[0]  # long controller names: the seed on a second tick line
        axes.set_xticks(axes.get_xticks(), labels=[t.get_text().replace(" (", "\n(") for t in axes.get_xticklabels()])
        made.caption += f" {selection}." + _reproduced(controllers, STEADY_STATE)
        entries.append(page.figure_entry("Steady-state blocks: best agents and PI", made, out_dir,
                                         stem(view, label, "steady_state_blocks")))
    for case_name in bench.test_case_names():
        case = bench.test_case(case_name)
        if not case.windows:
            continue
        traces = {name: controllers.run(name, case_name).trace for name in controllers.controllers}
        made = timeseries.timeseries_figure(traces, bench.tracked_signals, case.windows,
                                            title=f"{bench.name}: {case_name}")
        made.caption += f" {selection}." + _reproduced(controllers, case_name)
        entries.append(page.figure_entry(f"Time series on {case_name}", made, out_dir,
                                         stem(view, label, f"timeseries_{case_name}")))
    worst = controllers.worst_sec()
    if worst is not None and STEADY_STATE in bench.test_case_names():
        entries.append(integrator_states(view, controllers, worst, label, out_dir))
    return entries


def integrator_states(view: SweepView, controllers: Controllers, worst: str, label: str,
                      out_dir: Path) -> page.Entry:
    """The SEC integrator states zeta of the worst SEC seed over the steady-state episode: where an
    integrator stays where a saturation or a policy bias left it, the offset remains."""
    trace = controllers.run(worst, STEADY_STATE).trace
    zeta = [(column, None, "normalised action") for column in trace.columns if column.startswith("zeta_")]
    title = f"Integrator states of {worst} on {STEADY_STATE}"
    if not zeta:
        return page.MissingEntry(title, "the trace has no integrator state (zeta) columns")
    steps = int(trace.loc[trace["episode"] == trace["episode"].min(), "step"].max())
    made = timeseries.timeseries_figure({worst: trace}, zeta, {"whole episode": (0, steps)},
                                        title=f"{view.benchmark.name}: SEC integrator states, {STEADY_STATE}")
    made.figure.set_size_inches(9, 3.6)  # one window: as wide as a page
    made.caption += (f" The SEC seed with the lowest mean_reward on {view.selection_case}, its integrator states "
                     "zeta (normalised action units) over the steady-state test: an integrator that stays where "
                     "a saturation or a policy bias left it leaves an offset.")
    return page.figure_entry(title, made, out_dir, stem(view, label, "integrator_states_worst_sec"))
