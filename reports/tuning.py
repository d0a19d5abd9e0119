"""What a report says of the studies behind a sweep: the study's figures, the tuning-vs-test gap of
each tuned variant, and the reproducibility card's data (search space, budgets in env steps and
CPU hours, seeds, incumbents, versions and revisions)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from reports import card, page, study_figures
from reports.view import SweepView


def study_section(view: SweepView, name: str, study, out_dir: Path) -> page.Section:
    entries = [page.figure_entry(f"{name}: {figure}", made, out_dir, f"study/{figure.replace(' ', '_')}")
               for figure, made in study_figures.study_figures(study).items()]
    return page.Section(f"Study {name}", entries)


def tuning_section(view: SweepView, studies: dict, out_dir: Path) -> page.Section | None:
    """Tuning score vs test-seed scores, for sweeps of study:NAME#K (configurations with a tuning value)."""
    tuned = [c for c in view.problem.variants if c.tuning_value is not None]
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


def sweep_budget(view: SweepView) -> dict[str, Any]:
    """The sweep's cost: a done cell trained its steps; another the steps it reported reaching. A
    cell of a batch spent its share of the batch's CPU time (its trial lasts the whole batch)."""
    cells = view.cells
    steps = np.where(cells["state"] == "done", view.problem.steps,
                     pd.to_numeric(cells["progress_steps"], errors="coerce").fillna(0))
    # the worker's CPU seconds where the cell recorded them (a shared machine's wall time is not
    # CPU time), else its wall time (cells stored before cpu_s was read)
    wall = pd.to_numeric(cells["duration_s"], errors="coerce")
    cpu = pd.to_numeric(cells["cpu_s"], errors="coerce") if "cpu_s" in cells else wall
    cpu_s = cpu.fillna(wall).fillna(0) / cells["batch_cells"].clip(lower=1)
    return card.study_budget(pd.DataFrame({"state": cells["state"], "env_steps": steps, "cpu_s": cpu_s}))


def study_budget(study, definition) -> dict[str, Any]:
    """A study's cost, pruned and failed trials included: a complete trial trained each of its seeds
    for the budget; a pruned or failed one up to its last reported step (steps count across seeds).
    The trials of one population (engine population) share its time."""
    budget = getattr(definition.problem, "budget_steps", 0)
    rows = []
    for trial in study.get_trials(deepcopy=False):
        if trial.state.name == "COMPLETE":
            steps = budget * len(trial.user_attrs.get("seeds", [None]))
        else:
            steps = max(trial.intermediate_values, default=0)
        duration = trial.user_attrs.get("cpu_s")     # the worker's CPU seconds, else the wall time
        if duration is None:
            duration = (trial.datetime_complete - trial.datetime_start).total_seconds() \
                if trial.datetime_complete and trial.datetime_start else 0.0
        # a trial of a population lasts the whole population: its share is the population's time over its trials
        duration /= len(trial.user_attrs.get("batch") or [trial.number])
        rows.append({"state": trial.state.name.lower(), "env_steps": steps, "cpu_s": duration})
    return card.study_budget(pd.DataFrame(rows, columns=["state", "env_steps", "cpu_s"]))


def card_data(view: SweepView, studies: dict) -> dict[str, Any]:
    from hpo.agents import schema
    from hpo.agents.rundir import read_run_record

    problem = view.problem
    # an integer field's signature reads "int int [1, 4]" (its kind, then its range text, which names
    # the kind too); it stays so in the studies' fingerprints, and is shown once here
    space = {f"{name}: {param}": text.replace("int int [", "int [", 1) for name, (_, definition) in studies.items()
             for param, text in definition.problem.search_signature().items()}
    if not space:
        space = {"(no search)": f"the sweep trains fixed configurations (--config {problem.source})"}
    budget = {f"sweep {view.name}": sweep_budget(view)}
    budget.update({f"study {name}": study_budget(study, definition) for name, (study, definition) in studies.items()})
    tuning = sorted({int(s) for s in problem.tuning_seeds}
                    | {int(s) for study, _ in studies.values() for t in study.get_trials(deepcopy=False)
                       for s in t.user_attrs.get("seeds", [])})
    incumbents = {}
    for config in problem.variants:
        for method, values in config.configs.items():
            paper = schema.paper_config(view.benchmark.name, method, problem.algo)
            changed = {k: f"{v:.4g}" if isinstance(v, float) else v for k, v in values.items() if paper.get(k) != v}
            incumbents[f"{method} ({config.label}; fields that differ from the paper's)"] = changed or {"(none)": "-"}
    records, damaged = [], []
    for run_dir in view.cells.loc[view.cells["state"] == "done", "run_dir"]:
        try:
            records.append(read_run_record(run_dir))
        except (OSError, ValueError) as exc:     # a removed or damaged run directory: listed, not fatal
            damaged.append(str(exc))
    data = {"search_space": space, "budget": budget, "tuning_seeds": tuning, "test_seeds": list(problem.seeds),
            "incumbents": incumbents}
    if damaged:
        data["damaged_run_records"] = damaged
    if records:
        revisions = Counter(r.git_revision for r in records)
        data["git_revision"] = ", ".join(f"{rev} ({n} cells)" if len(revisions) > 1 else rev
                                         for rev, n in revisions.items())
        data["versions"] = records[0].versions
    return data
