"""Result tables: the paper's form (best agent per method and the PI) and the seed statistics it
lacked, written three times: CSV for tools, Markdown for people, LaTeX (booktabs) for a paper.

Input of the builders: a per-seed results frame with columns `method`, `seed`, `test_case` and
one column per metric (NaN where a seed failed or was not evaluated), and the PI's value per test
case. Cells that have no number hold the reason as text (e.g. "n/a (no finished seed)"), so no
table ever shows `nan`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import pandas as pd

from envs.errors import InputError
from reports import stats

MISSING = "n/a"   # what a Markdown cell says where the table has no value (NaN, None)


def markdown_table(table: pd.DataFrame, floatfmt: str = ".5g", index: bool = True) -> str:
    """`table` as Markdown; absent values read "n/a" (tabulate only replaces None, not NaN)."""
    present = table.astype(object).where(table.notna(), None)
    return present.to_markdown(floatfmt=floatfmt, missingval=MISSING, index=index)


NOT_MEASURED = "n/a (not measured)"
NO_SEED = "n/a (no finished seed)"
ONE_SEED = "n/a (fewer than 2 seeds)"
NO_PI = "n/a (no PI result)"
NO_PAIR = "n/a (no seed finished by both)"

# The case the paper picks its best agents on (its validation case, docs/evaluation.md, the paper's numbers), per
# benchmark.
PAPER_SELECTION_CASE: dict[str, str] = {"grid": "validation", "drive": "references"}

# docs/evaluation.md, the paper's numbers (the paper's result tables): best SEC, best DDPG, PI per test case of this
# tool.
# The paper's load-step / reference-change rows are left out: their windows are unknown (docs/evaluation.md).
PAPER_RESULTS: dict[str, dict[str, tuple[float, float, float]]] = {
    "grid": {"validation": (-0.0322, -0.0572, -0.0332), "steady-state": (-0.0273, -0.0528, -0.0276)},
    "drive": {"references": (-0.0745, -0.1443, -0.0371), "steady-state": (-0.0473, -0.1236, -0.0002)},
}


@dataclass
class CaptionedTable:
    table: pd.DataFrame
    caption: str


class TableFiles(NamedTuple):
    csv: Path
    markdown: Path
    latex: Path


def write_table(table: pd.DataFrame, stem: Path, floatfmt: str = ".5g", absent: str = NOT_MEASURED) -> TableFiles:
    """Write `table` to `stem`.csv (numbers at full precision), `stem`.md and `stem`.tex (numbers
    as `floatfmt`); a NaN cell is written as `absent`."""
    shown = formatted(table, floatfmt, absent)
    levels, columns = shown.index.nlevels, len(shown.columns)
    flat = shown.rename_axis([name or "" for name in shown.index.names]).reset_index()
    markdown = flat.to_markdown(index=False, disable_numparse=True,  # cells are formatted already
                                colalign=["left"] * levels + ["right"] * columns) + "\n"
    latex = (shown.style.format(escape="latex").format_index(escape="latex", axis=0)
             .format_index(escape="latex", axis=1)
             .to_latex(hrules=True, sparse_index=False, column_format="l" * levels + "r" * columns))
    files = TableFiles(stem.with_suffix(".csv"), stem.with_suffix(".md"), stem.with_suffix(".tex"))
    stem.parent.mkdir(parents=True, exist_ok=True)
    table.astype(object).where(table.notna(), absent).to_csv(files.csv)
    files.markdown.write_text(markdown)
    files.latex.write_text(latex)
    return files


def formatted(table: pd.DataFrame, floatfmt: str = ".5g", absent: str = NOT_MEASURED) -> pd.DataFrame:
    """The table as text cells: floats as `floatfmt`, integers as they are, NaN as `absent`."""
    def cell(value):
        if isinstance(value, (bool, np.bool_)):
            return str(value)
        if isinstance(value, (int, np.integer)):
            return str(int(value))
        if isinstance(value, (float, np.floating)):
            return absent if np.isnan(value) else format(float(value), floatfmt)
        return absent if value is None else str(value)
    return table.apply(lambda column: column.map(cell))


def _values(results: pd.DataFrame, method: str, test_case: str, metric: str) -> pd.Series:
    """The metric per seed (index: seed, sorted, so that bootstrap draws do not depend on the row
    order of the stored results) of `method` on `test_case`, failed/missing seeds dropped."""
    rows = results[(results["method"] == method) & (results["test_case"] == test_case)]
    return rows.set_index("seed")[metric].dropna().sort_index()


def _check_results(results: pd.DataFrame, metric: str) -> None:
    absent = {"method", "seed", "test_case", metric} - set(results.columns)
    if absent:
        raise InputError(f"results: column(s) {', '.join(sorted(absent))} missing "
                         f"(need method, seed, test_case and the metric {metric!r})")
    repeated = results.duplicated(["method", "seed", "test_case"])
    if repeated.any():
        first = results[repeated].iloc[0]
        raise InputError(f"results: seed {first['seed']} of {first['method']} appears twice on {first['test_case']}")


def _interval(ci, why: str):
    return (ci[0], ci[1]) if ci is not None else (why, why)


def seed_statistics(results: pd.DataFrame, pi: Mapping[str, float], *, metric: str = "mean_reward",
                    failure_factor: float = 2.0, methods: Sequence[str] | None = None,
                    test_cases: Sequence[str] | None = None, confidence: float = 0.95,
                    seed: int = 0) -> CaptionedTable:
    """Per test case and method over its seeds: median, IQR, IQM with a bootstrap CI and the failure
    rate (share of seeds with metric < failure_factor * PI). `methods`/`test_cases` name the rows
    expected (default: those in `results`), so a combination without results still gets its row."""
    _check_results(results, metric)
    methods = list(methods or dict.fromkeys(results["method"]))
    test_cases = list(test_cases or dict.fromkeys(results["test_case"]))
    level = f"{confidence:.0%}"
    failure_column = f"failure rate (below {failure_factor:g} x PI)"
    rows = {}
    for case in test_cases:
        for method in methods:
            values = _values(results, method, case, metric)
            entered = results[(results["method"] == method) & (results["test_case"] == case)]
            row = {"seeds": len(values), "failed or missing": len(entered) - len(values)}
            if len(values):
                q25, median, q75 = np.percentile(values, [25, 50, 75])
                row.update({"median": median, "IQR q25": q25, "IQR q75": q75,
                            "IQM": stats.interquartile_mean(values)})
            else:
                row.update(dict.fromkeys(["median", "IQR q25", "IQR q75", "IQM"], NO_SEED))
            low, high = _interval(stats.interquartile_mean_ci([values], confidence, seed),
                                  NO_SEED if values.empty else ONE_SEED)
            row.update({f"IQM {level} CI low": low, f"IQM {level} CI high": high})
            if case not in pi:
                row[failure_column] = NO_PI
            else:
                row[failure_column] = stats.failure_rate(values, pi[case], failure_factor) if len(values) else NO_SEED
            rows[(case, method)] = row
    table = pd.DataFrame.from_dict(rows, orient="index").astype(object)
    table.index = pd.MultiIndex.from_tuples(table.index, names=["test case", "method"])
    caption = (f"Seed statistics of {metric} per test case and method: median and interquartile range, the "
               f"interquartile mean (IQM) with a {level} percentile bootstrap CI ({stats.N_RESAMPLES} resamples, "
               f"seed {seed}), and the failure rate, the share of seeds whose metric is below "
               f"{failure_factor:g} times the PI's (error more than {failure_factor:g} x the PI's). "
               "Failed or missing seeds are counted, not included.")
    return CaptionedTable(table, caption)


def sec_vs_ddpg(results: pd.DataFrame, *, metric: str = "mean_reward", sec: str = "sec-ddpg",
                ddpg: str = "ddpg", test_cases: Sequence[str] | None = None, confidence: float = 0.95,
                seed: int = 0) -> CaptionedTable:
    """Per test case: the improvement of SEC's IQM over DDPG's in percent with its bootstrap CI,
    P(SEC beats DDPG) paired by seed with its CI, and the Mann-Whitney U p-value."""
    _check_results(results, metric)
    test_cases = list(test_cases or dict.fromkeys(results["test_case"]))
    level = f"{confidence:.0%}"
    rows = {}
    for case in test_cases:
        a, b = _values(results, sec, case, metric), _values(results, ddpg, case, metric)
        row = {}
        if len(a) and len(b):
            point, ci = stats.improvement_ci(a, b, confidence, seed)
            low, high = _interval(ci, ONE_SEED)
            row.update({"IQM improvement (%)": point, f"{level} CI low": low, f"{level} CI high": high})
        else:
            row.update(dict.fromkeys(["IQM improvement (%)", f"{level} CI low", f"{level} CI high"], NO_SEED))
        paired = stats.probability_sec_beats_ddpg(a, b, confidence, seed)
        if paired is None:
            row.update(dict.fromkeys(["P(SEC beats DDPG)", "P CI low", "P CI high"], NO_PAIR) | {"pairs": 0})
        else:
            p, pairs, ci = paired
            low, high = _interval(ci, "n/a (fewer than 2 pairs)")
            row.update({"P(SEC beats DDPG)": p, "P CI low": low, "P CI high": high, "pairs": pairs})
        p_value = stats.mann_whitney_p(a.to_numpy(), b.to_numpy())
        row["Mann-Whitney U p"] = NO_SEED if p_value is None else p_value
        rows[case] = row
    table = pd.DataFrame.from_dict(rows, orient="index").astype(object)
    table.index.name = "test case"
    caption = (f"{sec} against {ddpg} on {metric}: improvement = 100 (1 - IQM_SEC / IQM_DDPG), the share by "
               f"which SEC's interquartile-mean error is smaller, with a {level} bootstrap CI (the two methods' "
               f"seeds resampled independently); P(SEC beats DDPG) over the seeds both finished, paired by seed "
               f"(ties count 1/2), with a paired bootstrap CI; two-sided Mann-Whitney U p-value.")
    return CaptionedTable(table, caption)


def best_seed(results: pd.DataFrame, method: str, selection_case: str, metric: str = "mean_reward",
              worst: bool = False) -> int | None:
    """The seed of `method` with the highest (`worst`: lowest) metric on `selection_case`; ties go
    to the lowest seed; None without a finished seed."""
    selection = _values(results, method, selection_case, metric)
    if selection.empty:
        return None
    return int(selection.idxmin() if worst else selection.idxmax())


def paper_table(results: pd.DataFrame, pi: Mapping[str, float], *, selection_case: str,
                metric: str = "mean_reward", sec: str = "sec-ddpg", ddpg: str = "ddpg",
                test_cases: Sequence[str] | None = None,
                paper: Mapping[str, tuple[float, float, float]] | None = None) -> CaptionedTable:
    """The paper's form: rows test cases, columns best SEC, best DDPG, PI. The best agent of a
    method is its seed with the highest metric on `selection_case` (the paper picks them on the
    validation case) and is reported on every test case, with the improvement in percent of the
    best SEC agent over the best DDPG agent (stats.improvement_percent). `paper` (e.g. PAPER_RESULTS["grid"]) adds
    the paper's three numbers beside them."""
    _check_results(results, metric)
    test_cases = list(test_cases or dict.fromkeys(results["test_case"]))
    columns, chosen = {}, []
    for label, method in (("best SEC", sec), ("best DDPG", ddpg)):
        best = best_seed(results, method, selection_case, metric)
        if best is None:
            columns[label] = dict.fromkeys(test_cases, f"n/a (no finished seed on {selection_case})")
            chosen.append(f"{method}: none")
            continue
        chosen.append(f"{method}: seed {best}")
        column = {}
        for case in test_cases:
            value = _values(results, method, case, metric).get(best)
            column[case] = value if value is not None else f"n/a (seed {best} has no {case} result)"
        columns[label] = column
    columns["PI"] = {case: pi.get(case, NO_PI) for case in test_cases}
    columns["best SEC over best DDPG (%)"] = {
        case: stats.improvement_percent(columns["best SEC"][case], columns["best DDPG"][case])
        if all(isinstance(columns[c][case], float) for c in ("best SEC", "best DDPG"))
        else "n/a (a best agent has no result)" for case in test_cases}
    if paper is not None:
        for j, label in enumerate(("paper SEC", "paper DDPG", "paper PI")):
            columns[label] = {case: paper[case][j] if case in paper else "n/a (not comparable with the paper)"
                              for case in test_cases}
    table = pd.DataFrame(columns, index=pd.Index(test_cases, name="test case")).astype(object)
    caption = (f"{metric} (mean per-step task reward, gamma = 0) of the best agent per method and the PI; best "
               f"= highest {metric} on {selection_case} ({'; '.join(chosen)}).")
    return CaptionedTable(table, caption)
