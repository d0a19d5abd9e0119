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
from pathlib import Path
from typing import Any

from envs.errors import InputError
from reports import card, curves, page
from reports.best_agents import Reevaluations
from reports.sections import config_sections, overview_section
from reports.tuning import card_data, study_section, tuning_section
from reports.view import TUNED, SweepView, metric_names, per_seed_results, tuned_view, variant_view


def build_report(sweep_name: str, out_dir: str | Path, storage_url: str | None = None, study_name: str | None = None,
                 band: str = "std", failure_factor: float = 2.0) -> Path:
    """Write the report of sweep `sweep_name` (and study `study_name`) into `out_dir`; returns its
    index.html. Every check runs before anything is written."""
    from envs.registry import get_benchmark
    from hpo.sweeps import results as sweep_results

    if band not in curves.BANDS:
        raise InputError(f"--band {band}: choose one of {', '.join(curves.BANDS)}")
    if not (isinstance(failure_factor, (int, float)) and math.isfinite(failure_factor) and failure_factor >= 1):
        raise InputError(f"failure factor = {failure_factor!r}: choose a number >= 1 (times the PI's error)")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a directory")
    results = sweep_results.results(sweep_name, storage_url=storage_url)
    if results.cells.empty:
        raise InputError(f"sweep {sweep_name!r} has no cells")
    studies = _studies(results.definition.problem.source, study_name, storage_url)
    benchmark = get_benchmark(results.definition.benchmark)
    problem = results.definition.problem
    view = SweepView(sweep_name, benchmark, problem, results.cells, results.baseline,
                     per_seed_results(results.cells, problem.test_cases, metric_names(benchmark)))
    status = sweep_results.status(sweep_name, storage_url=storage_url)

    out_dir.mkdir(parents=True, exist_ok=True)
    sections = [overview_section(view, status.text(), out_dir)]
    runs = Reevaluations()      # an agent shown in several sections is re-evaluated once
    tuned = tuned_view(view)
    if tuned is not None:
        sections += config_sections(tuned, TUNED, out_dir, band=band, failure_factor=failure_factor, runs=runs,
                                    title=" (each method's best tuned trial)")
    for variant in problem.variants:
        sections += config_sections(variant_view(view, variant.label), variant.label, out_dir, band=band,
                                    failure_factor=failure_factor, runs=runs)
    sections += [study_section(view, name, study, out_dir)
                 for name, (study, _) in studies.items() if name == study_name]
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
    """{name: (study, definition)}: the study asked for and the studies the sweep's configurations
    came from (`study:NAME[#K]`, several joined by "+"), read-only; a missing source study is left
    out (the card says so)."""
    from hpo.execution import storage
    from hpo.studies.store import open_study

    url = storage.resolve_url(storage_url)
    found = {}
    if study_name is not None:
        found[study_name] = open_study(url, study_name, read_only=True)
    if source.startswith("study:"):
        for part in source.split("+"):
            name = part[len("study:"):].partition("#")[0]
            if name not in found and storage.study_exists(url, name):
                found[name] = open_study(url, name, read_only=True)
    return found
