"""The report of one seed sweep (`sec-hpo report`): the figures and tables of the paper's results
section, and what the paper lacked, from the sweep's stored results, in one folder with index.html.

Nothing is trained again. Per configuration of the sweep, the best agent of each method (the seed
with the highest mean reward on the selection case: the paper picks them on its validation case)
and the worst SEC seed are re-evaluated from their saved models with traces, for the steady-state
blocks, the time series on the benchmark's windows and the integrator states; the PI runs the same
test cases. Cells that are not done are listed on the page and left out of every figure and table
(the tables count them). Storage is read through hpo.sweeps and hpo.studies only.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.errors import InputError
from reports import boxplots, card, curves, page, study_figures, tables, timeseries
from reports.figures import Missing

STEADY_STATE = "steady-state"
SEC, DDPG = "sec-ddpg", "ddpg"
REWARDS = ("mean_reward", "mean_reward_noise_free")


@dataclass
class SweepView:
    """What the report reads of one sweep: its definition, per-seed results and the baseline."""

    name: str
    benchmark: Any                       # envs.benchmark.Benchmark
    problem: Any                         # hpo.studies.sweep_problem.SweepProblem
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


def build_report(sweep_name: str, out_dir: str | Path, storage_url: str | None = None, study_name: str | None = None,
                 band: str = "std", failure_factor: float = 2.0) -> Path:
    """Write the report of sweep `sweep_name` (and study `study_name`) into `out_dir`; returns its
    index.html. Every check runs before anything is written."""
    from envs.registry import get_benchmark
    from hpo import sweeps

    if band not in curves.BANDS:
        raise InputError(f"--band {band}: choose one of {', '.join(curves.BANDS)}")
    if not (isinstance(failure_factor, (int, float)) and math.isfinite(failure_factor) and failure_factor >= 1):
        raise InputError(f"failure factor = {failure_factor!r}: choose a number >= 1 (times the PI's error)")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a directory")
    results = sweeps.results(sweep_name, storage_url=storage_url)
    if results.cells.empty:
        raise InputError(f"sweep {sweep_name!r} has no cells")
    studies = _studies(results.definition.problem.source, study_name, storage_url)
    benchmark = get_benchmark(results.definition.benchmark)
    problem = results.definition.problem
    view = SweepView(sweep_name, benchmark, problem, results.cells, results.baseline,
                     per_seed_results(results.cells, problem.test_cases, metric_names(benchmark)))
    status = sweeps.status(sweep_name, storage_url=storage_url)

    out_dir.mkdir(parents=True, exist_ok=True)
    sections = [overview_section(view, status.text(), out_dir)]
    for config in problem.configs:
        sections += config_sections(view, config.label, out_dir, band=band, failure_factor=failure_factor)
    sections += [study_section(view, name, study, out_dir) for name, (study, _) in studies.items() if name == study_name]
    tuning = tuning_section(view, studies, out_dir)
    if tuning is not None:
        sections.append(tuning)
    card_text = card.reproducibility_card(card_data(view, studies), title=f"Reproducibility card: sweep {sweep_name}")
    (out_dir / "card.md").write_text(card_text)
    sections.append(page.Section("Reproducibility", [page.TextEntry(
        "Reproducibility card (card.md; CPU hours = wall time of the one-thread workers' trials and cells)",
        card_text)]))
    return page.write_index(out_dir, sections, title=f"sec-hpo report: sweep {sweep_name} ({benchmark.name})")


def _studies(source: str, study_name: str | None, storage_url: str | None) -> dict[str, tuple[Any, Any]]:
    """{name: (study, definition)}: the study asked for and the study the sweep's configurations
    came from (`study:NAME[#K]`), read-only; a missing source study is left out (the card says so)."""
    from hpo import storage
    from hpo.studies import open_study

    url = storage.resolve_url(storage_url)
    found = {}
    if study_name is not None:
        found[study_name] = open_study(url, study_name, read_only=True)
    if source.startswith("study:"):
        name = source[len("study:"):].partition("#")[0]
        if name not in found and storage.study_exists(url, name):
            found[name] = open_study(url, name, read_only=True)
    return found


def _stem(view: SweepView, label: str, name: str) -> str:
    """File stem of a figure or table; prefixed by the configuration where the sweep has several."""
    return name if len(view.problem.configs) == 1 else f"{label}/{name}"


# --- sections ---------------------------------------------------------------------------------------

def overview_section(view: SweepView, status_text: str, out_dir: Path) -> page.Section:
    cells = view.cells
    entries: list[page.Entry] = [page.TextEntry(f"Sweep {view.name}", status_text)]
    not_done = cells[cells["state"] != "done"]
    if len(not_done):
        listed = "; ".join(f"{c.method} seed {c.seed} ({c.config}) {c.state}" + (f": {c.error}" if c.error else "")
                           for c in not_done.head(10).itertuples())
        more = f"; and {len(not_done) - 10} more" if len(not_done) > 10 else ""
        entries.append(page.MissingEntry(
            f"{len(not_done)} of {len(cells)} cells not done",
            f"{listed}{more}. They are left out of every figure and table (the tables count them as failed or "
            f"missing); `sec-hpo sweep resume {view.name}` runs them again."))
        table = not_done[["config", "method", "seed", "state", "error"]].astype(object)
        table = table.where(table.notna(), "").set_index(["config", "method", "seed"])
        entries.append(page.table_entry("Cells not done", tables.CaptionedTable(
            table, "Every cell of the sweep that is not done, with its state and the error it recorded."),
            out_dir, "tables/cells_not_done"))
    pi = pd.DataFrame(view.baseline).T.drop(columns="test_case", errors="ignore").astype(float)
    if not any(REWARDS[1] in view.rewards(case) for case in view.baseline):
        pi = pi.drop(columns=REWARDS[1], errors="ignore")  # no measurement noise: the same numbers twice
    pi.index.name = "test case"
    entries.append(page.table_entry("PI baseline", tables.CaptionedTable(
        pi, f"The {view.benchmark.name} baseline (PI with the paper's gains) on every test case of the sweep, run "
            f"once per sweep: mean rewards, RMS error and offset per axis [{_unit(view)}]."),
        out_dir, "tables/pi_baseline"))
    return page.Section("Sweep", entries)


def _unit(view: SweepView) -> str:
    return ", ".join(sorted({signal.unit for signal in view.benchmark.tracked_signals}))


def config_sections(view: SweepView, label: str, out_dir: Path, *, band: str,
                    failure_factor: float) -> list[page.Section]:
    """Learning curves, box plots, tables, and the re-evaluated best agents of one configuration."""
    rows = view.per_seed[view.per_seed["config"] == label]
    cells = view.cells[view.cells["config"] == label]
    of = f" ({label})" if len(view.problem.configs) > 1 else ""
    return [page.Section(f"Learning curves{of}", [learning_curves(view, label, cells, out_dir, band)]),
            page.Section(f"Per-seed metrics{of}", box_plots(view, label, rows, out_dir)),
            page.Section(f"Tables{of}", result_tables(view, label, rows, out_dir, failure_factor)),
            page.Section(f"Best agents re-evaluated{of}", best_agent_figures(view, label, rows, cells, out_dir))]


def learning_curves(view: SweepView, label: str, cells: pd.DataFrame, out_dir: Path, band: str) -> page.Entry:
    from hpo.runs import RunDirectory

    done = cells[cells["state"] == "done"]
    by_method, unreadable = {}, []
    for cell in done.itertuples():
        try:
            by_method.setdefault(cell.method, []).append(RunDirectory(cell.run_dir).read_curve())
        except OSError:
            unreadable.append(f"{cell.method} seed {cell.seed}")
    by_method = {m: by_method[m] for m in view.methods if m in by_method}
    title = f"Learning curves, {view.benchmark.name}"
    if not by_method:
        return page.MissingEntry(title, f"no done cell of configuration {label} has a readable learning curve")
    made = curves.learning_curve_figure(by_method, band=band, title=f"{view.benchmark.name}: {label}")
    absent = [m for m in view.methods if m not in by_method]
    if not isinstance(made, Missing):
        made.caption += f" No finished run of {', '.join(absent)}." if absent else ""
        made.caption += f" Without a readable curve.csv: {', '.join(unreadable)}." if unreadable else ""
    return page.figure_entry(title, made, out_dir, _stem(view, label, "learning_curves"))


def box_plots(view: SweepView, label: str, rows: pd.DataFrame, out_dir: Path) -> list[page.Entry]:
    entries = []
    for case in view.test_cases:
        metrics = view.rewards(case) + (["rms_error"] if case == STEADY_STATE else [])
        for metric in metrics:
            pi = view.baseline.get(case, {}).get(metric)
            made = boxplots.metric_boxplot(rows, test_case=case, metric=metric, methods=view.methods,
                                           pi=None if pi is None else float(pi))
            entries.append(page.figure_entry(f"{case}: {metric}", made, out_dir,
                                             _stem(view, label, f"box_{case}_{metric}")))
    return entries


def result_tables(view: SweepView, label: str, rows: pd.DataFrame, out_dir: Path,
                  failure_factor: float) -> list[page.Entry]:
    pi = view.pi("mean_reward")
    paper = tables.paper_table(rows, pi, selection_case=view.selection_case, test_cases=view.test_cases,
                               paper=tables.PAPER_RESULTS.get(view.benchmark.name))
    paper.caption += (" The paper's columns are its published numbers (its budget and seeds, not this sweep's); "
                      "its load-step / reference-change rows are not comparable (SPEC section 5).")
    entries = [page.table_entry("Paper table", paper, out_dir, _stem(view, label, "tables/paper_table")),
               page.table_entry("Seed statistics", tables.seed_statistics(
                   rows, pi, failure_factor=failure_factor, methods=view.methods, test_cases=view.test_cases),
                   out_dir, _stem(view, label, "tables/seed_statistics"))]
    if {SEC, DDPG} <= set(view.methods):
        entries.append(page.table_entry("SEC-DDPG against DDPG", tables.sec_vs_ddpg(rows, test_cases=view.test_cases),
                                        out_dir, _stem(view, label, "tables/sec_vs_ddpg")))
    entries.append(page.table_entry("Control metrics", control_table(view, rows), out_dir,
                                    _stem(view, label, "tables/control_metrics")))
    return entries


def control_table(view: SweepView, rows: pd.DataFrame) -> tables.CaptionedTable:
    """Per test case: the median over each method's finished seeds of the RMS error and the offset
    per axis, and the PI's values."""
    metrics = [m for m in metric_names(view.benchmark) if m not in REWARDS]
    table = {}
    for case in view.test_cases:
        for method in view.methods:
            done = rows[(rows["test_case"] == case) & (rows["method"] == method)].dropna(subset=metrics)
            table[(case, f"{method} median ({len(done)} seeds)")] = (
                {m: float(done[m].median()) for m in metrics} if len(done) else dict.fromkeys(metrics, tables.NO_SEED))
        table[(case, "PI")] = {m: view.baseline.get(case, {}).get(m, tables.NO_PI) for m in metrics}
    frame = pd.DataFrame.from_dict(table, orient="index").astype(object)
    frame.index = pd.MultiIndex.from_tuples(frame.index, names=["test case", "controller"])
    caption = (f"Control metrics on the true (noise-free) signals, in {_unit(view)}: RMS tracking error over the "
               "scored steps and all axes, and per axis the offset (mean over blocks of |mean error in the "
               "block|); median over the finished seeds of each method, and the PI.")
    return tables.CaptionedTable(frame, caption)


# --- the re-evaluated best agents -------------------------------------------------------------------

class Controllers:
    """The best agent per method, the worst SEC seed and the PI, each run on a test case with a
    trace at most once."""

    def __init__(self, view: SweepView, rows: pd.DataFrame, cells: pd.DataFrame):
        from hpo.evaluation import load_agent

        self.view, self.rows, self.results = view, rows, {}
        self.agents: dict[str, Any] = {}
        self.chosen: dict[str, tuple[str, int]] = {}          # controller label -> (method, seed)
        for method, role, worst in ((SEC, "best", False), (DDPG, "best", False), (SEC, "worst", True)):
            seed = tables.best_seed(rows, method, view.selection_case, worst=worst)
            if seed is None:
                continue
            label = f"{role} {method.upper()} (seed {seed})"
            if any(chosen == (method, seed) for chosen in self.chosen.values()):
                continue  # the worst SEC seed is the best one: one SEC agent
            run_dir = cells.loc[(cells["method"] == method) & (cells["seed"] == seed), "run_dir"].iloc[0]
            self.agents[label] = load_agent(run_dir)
            self.chosen[label] = (method, seed)
        self.controllers = [label for label in self.chosen if label.startswith("best")] + ["PI"]

    def worst_sec(self) -> str | None:
        return next((label for label in self.chosen if label.startswith("worst")), None) or \
            next((label for label, (method, _) in self.chosen.items() if method == SEC), None)

    def run(self, label: str, case_name: str):
        from hpo.evaluation import evaluate_model

        if (label, case_name) not in self.results:
            case = self.view.benchmark.test_case(case_name)
            if label == "PI":
                result = case.run(self.view.benchmark.baseline(), trace=True)
            else:
                agent = self.agents[label]
                result = evaluate_model(agent.model, agent.record, case, trace=True)
            self.results[(label, case_name)] = result
        return self.results[(label, case_name)]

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
                       out_dir: Path) -> list[page.Entry]:
    bench = view.benchmark
    try:
        controllers = Controllers(view, rows, cells)
    except (OSError, ValueError) as exc:  # a done cell's saved model is gone or unreadable
        return [page.MissingEntry("Best agents", f"a best agent's saved model cannot be loaded: {exc}")]
    selection = f"best = highest mean_reward on {view.selection_case}"
    if not controllers.agents:
        return [page.MissingEntry("Best agents", f"no finished seed of {', '.join(view.methods)} on "
                                                 f"{view.selection_case} to re-evaluate")]
    entries = []
    if STEADY_STATE in bench.test_case_names():
        case = bench.test_case(STEADY_STATE)
        blocks = {name: block_means(controllers.run(name, STEADY_STATE), case.metric) for name in controllers.controllers}
        made = boxplots.steady_state_boxplot(blocks, title=f"{bench.name} steady state")
        axes = made.figure.axes[0]  # long controller names: the seed on a second tick line
        axes.set_xticks(axes.get_xticks(), labels=[t.get_text().replace(" (", "\n(") for t in axes.get_xticklabels()])
        made.caption += f" {selection}." + _reproduced(controllers, STEADY_STATE)
        entries.append(page.figure_entry("Steady-state blocks: best agents and PI", made, out_dir,
                                         _stem(view, label, "steady_state_blocks")))
    for case_name in bench.test_case_names():
        case = bench.test_case(case_name)
        if not case.windows:
            continue
        traces = {name: controllers.run(name, case_name).trace for name in controllers.controllers}
        made = timeseries.timeseries_figure(traces, bench.tracked_signals, case.windows,
                                            title=f"{bench.name}: {case_name}")
        made.caption += f" {selection}." + _reproduced(controllers, case_name)
        entries.append(page.figure_entry(f"Time series on {case_name}", made, out_dir,
                                         _stem(view, label, f"timeseries_{case_name}")))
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
    return page.figure_entry(title, made, out_dir, _stem(view, label, "integrator_states_worst_sec"))


# --- studies ------------------------------------------------------------------------------------------

def study_section(view: SweepView, name: str, study, out_dir: Path) -> page.Section:
    entries = [page.figure_entry(f"{name}: {figure}", made, out_dir, f"study/{figure.replace(' ', '_')}")
               for figure, made in study_figures.study_figures(study).items()]
    return page.Section(f"Study {name}", entries)


def tuning_section(view: SweepView, studies: dict, out_dir: Path) -> page.Section | None:
    """Tuning score vs test-seed scores, for sweeps of study:NAME#K (configurations with a tuning value)."""
    tuned = [c for c in view.problem.configs if c.tuning_value is not None]
    if not tuned:
        return None
    source = view.problem.source[len("study:"):].partition("#")[0]
    method = studies[source][1].method if source in studies else None
    case = view.problem.primary_test_case
    rows = view.per_seed[(view.per_seed["test_case"] == case)
                         & ((view.per_seed["method"] == method) if method else True)]
    scores = pd.DataFrame([{"trial": c.label, "tuning_score": c.tuning_value, "test_score": r.mean_reward}
                           for c in tuned for r in rows[rows["config"] == c.label].itertuples()])
    title = "Tuning score against test-seed scores"
    if scores.empty or scores["test_score"].isna().all():
        return page.Section("Tuning vs test", [page.MissingEntry(title, "no test seed of a re-validated "
                                                                        "configuration is done")])
    made = study_figures.tuning_vs_test_figure(scores)
    made.caption += (f" Test scores: mean_reward on {case} of {method or 'every method'}; tuning scores: the "
                     f"study's objective.")
    return page.Section("Tuning vs test", [page.figure_entry(title, made, out_dir, "tuning_vs_test")])


# --- reproducibility card ----------------------------------------------------------------------------

def sweep_budget(view: SweepView) -> dict[str, Any]:
    """The sweep's cost: a done cell trained its steps; another the steps it reported reaching."""
    cells = view.cells
    steps = np.where(cells["state"] == "done", view.problem.steps,
                     pd.to_numeric(cells["progress_steps"], errors="coerce").fillna(0))
    return card.study_budget(pd.DataFrame({"state": cells["state"], "env_steps": steps,
                                           "cpu_s": pd.to_numeric(cells["duration_s"], errors="coerce").fillna(0)}))


def study_budget(study, definition) -> dict[str, Any]:
    """A study's cost, pruned and failed trials included: a complete trial trained each of its seeds
    for the budget; a pruned or failed one up to its last reported step (steps count across seeds)."""
    budget = getattr(definition.problem, "budget_steps", 0)
    rows = []
    for trial in study.get_trials(deepcopy=False):
        if trial.state.name == "COMPLETE":
            steps = budget * len(trial.user_attrs.get("seeds", [None]))
        else:
            steps = max(trial.intermediate_values, default=0)
        duration = (trial.datetime_complete - trial.datetime_start).total_seconds() \
            if trial.datetime_complete and trial.datetime_start else 0.0
        rows.append({"state": trial.state.name.lower(), "env_steps": steps, "cpu_s": duration})
    return card.study_budget(pd.DataFrame(rows, columns=["state", "env_steps", "cpu_s"]))


def card_data(view: SweepView, studies: dict) -> dict[str, Any]:
    from hpo import schema
    from hpo.runs import read_run_record

    problem = view.problem
    space = {f"{name}: {param}": text for name, (_, definition) in studies.items()
             for param, text in definition.problem.search_signature().items()}
    if not space:
        space = {"(no search)": f"the sweep trains fixed configurations (--config {problem.source})"}
    budget = {f"sweep {view.name}": sweep_budget(view)}
    budget.update({f"study {name}": study_budget(study, definition) for name, (study, definition) in studies.items()})
    tuning = sorted({int(s) for s in problem.tuning_seeds}
                    | {int(s) for study, _ in studies.values() for t in study.get_trials(deepcopy=False)
                       for s in t.user_attrs.get("seeds", [])})
    incumbents = {}
    for config in problem.configs:
        for method, values in config.configs.items():
            paper = schema.paper_config(view.benchmark.name, method, problem.algo)
            changed = {k: f"{v:.4g}" if isinstance(v, float) else v for k, v in values.items() if paper.get(k) != v}
            incumbents[f"{method} ({config.label}; fields that differ from the paper's)"] = changed or {"(none)": "-"}
    records = [read_run_record(d) for d in view.cells.loc[view.cells["state"] == "done", "run_dir"]]
    data = {"search_space": space, "budget": budget, "tuning_seeds": tuning, "test_seeds": list(problem.seeds),
            "incumbents": incumbents}
    if records:
        revisions = Counter(r.git_revision for r in records)
        data["git_revision"] = ", ".join(f"{rev} ({n} cells)" if len(revisions) > 1 else rev
                                         for rev, n in revisions.items())
        data["versions"] = records[0].versions
    return data
