"""The report's sections per sweep variant: the overview, learning curves, box plots and the result
tables (the re-evaluated best agents are reports.best_agents)."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from envs.errors import InputError
from reports import boxplots, curves, page, tables
from reports.best_agents import Reevaluations, best_agent_figures
from reports.figures import Missing
from reports.view import DDPG, REWARDS, SEC, STEADY_STATE, SweepView, metric_names, stem, unit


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
            f"once per sweep: mean rewards, RMS error and offset per axis [{unit(view)}]."),
        out_dir, "tables/pi_baseline"))
    return page.Section("Sweep", entries)


def config_sections(view: SweepView, label: str, out_dir: Path, *, band: str, failure_factor: float,
                    runs: Reevaluations, title: str | None = None) -> list[page.Section]:
    """Learning curves, box plots, tables, and the re-evaluated best agents of one configuration
    (`title`: the sections' suffix; default the label where the sweep has several; `runs`: the
    report's re-evaluations, shared by its sections)."""
    rows = view.per_seed[view.per_seed["config"] == label]
    cells = view.cells[view.cells["config"] == label]
    of = title if title is not None else f" ({label})" if len(view.problem.variants) > 1 else ""
    return [page.Section(f"Learning curves{of}", [learning_curves(view, label, cells, out_dir, band)]),
            page.Section(f"Per-seed metrics{of}", box_plots(view, label, rows, out_dir)),
            page.Section(f"Tables{of}", result_tables(view, label, rows, out_dir, failure_factor)),
            page.Section(f"Best agents re-evaluated{of}", best_agent_figures(view, label, rows, cells, out_dir, runs))]


def learning_curves(view: SweepView, label: str, cells: pd.DataFrame, out_dir: Path, band: str) -> page.Entry:
    from hpo.agents.rundir import RunDirectory

    done = cells[cells["state"] == "done"]
    by_method, unreadable = {}, []
    for cell in done.itertuples():
        try:
            by_method.setdefault(cell.method, []).append(RunDirectory(cell.run_dir).read_curve())
        except (OSError, InputError):      # missing, a special file, or damaged: listed in the caption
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
    return page.figure_entry(title, made, out_dir, stem(view, label, "learning_curves"))


def box_plots(view: SweepView, label: str, rows: pd.DataFrame, out_dir: Path) -> list[page.Entry]:
    entries = []
    for case in view.test_cases:
        metrics = view.rewards(case) + (["rms_error"] if case == STEADY_STATE else [])
        for metric in metrics:
            pi = view.baseline.get(case, {}).get(metric)
            made = boxplots.metric_boxplot(rows, test_case=case, metric=metric, methods=view.methods,
                                           pi=None if pi is None else float(pi))
            entries.append(page.figure_entry(f"{case}: {metric}", made, out_dir,
                                             stem(view, label, f"box_{case}_{metric}")))
    return entries


def result_tables(view: SweepView, label: str, rows: pd.DataFrame, out_dir: Path,
                  failure_factor: float) -> list[page.Entry]:
    pi = view.pi("mean_reward")
    paper = tables.paper_table(rows, pi, selection_case=view.selection_case, test_cases=view.test_cases,
                               paper=tables.PAPER_RESULTS.get(view.benchmark.name))
    paper.caption += (" The paper's columns are its published numbers (its budget and seeds, not this sweep's); "
                      "its load-step / reference-change rows are not comparable (docs/evaluation.md).")
    entries = [page.table_entry("Paper table", paper, out_dir, stem(view, label, "tables/paper_table")),
               page.table_entry("Seed statistics", tables.seed_statistics(
                   rows, pi, failure_factor=failure_factor, methods=view.methods, test_cases=view.test_cases),
                   out_dir, stem(view, label, "tables/seed_statistics"))]
    if {SEC, DDPG} <= set(view.methods):
        entries.append(page.table_entry("SEC-DDPG against DDPG", tables.sec_vs_ddpg(rows, test_cases=view.test_cases),
                                        out_dir, stem(view, label, "tables/sec_vs_ddpg")))
    entries.append(page.table_entry("Control metrics", control_table(view, rows), out_dir,
                                    stem(view, label, "tables/control_metrics")))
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
    caption = (f"Control metrics on the true (noise-free) signals, in {unit(view)}: RMS tracking error over the "
               "scored steps and all axes, and per axis the offset (mean over blocks of |mean error in the "
               "block|); median over the finished seeds of each method, and the PI.")
    return tables.CaptionedTable(frame, caption)
