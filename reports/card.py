"""The reproducibility card of a report (Markdown): what was searched, what it cost, which seeds,
what won, and with which code — the checklist of Eimer et al. (ICML 2023) for HPO in RL.

Input, a plain dict (every key optional; an absent one is written as "not recorded"):
  search_space: {parameter: description, e.g. "log-uniform [1e-5, 1e-2]"}
  budget:       {stage: {"env_steps": int, "cpu_hours": float, "trials": {state: count}}}
                (a stage is e.g. "study grid_sec" or "sweep"; pruned and failed trials included)
  tuning_seeds, test_seeds: lists of ints
  incumbents:   {method: {parameter: value}}
  versions:     {package: version}
  git_revision: str
"""
from __future__ import annotations

import re
from typing import Any, Mapping

import pandas as pd

NOT_RECORDED = "not recorded"


def study_budget(trials: pd.DataFrame) -> dict[str, Any]:
    """A budget entry from one row per trial (columns state, env_steps, cpu_s): every trial counts,
    pruned and failed ones too, since they cost the same compute."""
    return {"env_steps": int(trials["env_steps"].sum()), "cpu_hours": float(trials["cpu_s"].sum()) / 3600.0,
            "trials": {str(state): int(n) for state, n in trials["state"].value_counts().sort_index().items()}}


def _seeds(seeds) -> str:
    """'1000: 0-999' (runs of consecutive seeds as ranges, in the given order)."""
    if seeds is None:
        return NOT_RECORDED
    if not len(seeds):
        return "none"
    runs: list[list[int]] = []
    for seed in (int(s) for s in seeds):
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return f"{len(seeds)}: " + ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


MARKDOWN_SPECIAL = re.compile(r"([\\`*\[\]<>|~])")    # markup anywhere in a line (links, emphasis, HTML, tables)


def code(text: Any) -> str:
    """`text` as an inline code span (literal in Markdown; a backtick in it becomes ')."""
    return "`" + " ".join(str(text).split()).replace("`", "'") + "`"


def md(text: Any) -> str:
    """`text` as Markdown text, not markup: backslash before each character Markdown or HTML would
    read (a study or parameter name such as `<img onerror=...>` or `*x*` shows as written)."""
    return MARKDOWN_SPECIAL.sub(r"\\\1", " ".join(str(text).split()))


def reproducibility_card(card: Mapping[str, Any], title: str = "Reproducibility card") -> str:
    lines = [f"# {title}", ""]
    lines += ["## Search space", ""]
    space = card.get("search_space")
    lines += [f"- {code(name)}: {md(text)}" for name, text in space.items()] if space else [f"- {NOT_RECORDED}"]
    lines += ["", "## Budget (pruned and failed trials included)", ""]
    budget = card.get("budget")
    if budget:
        lines += ["| stage | env steps | CPU hours | trials |", "|---|---|---|---|"]
        for stage, entry in budget.items():
            trials = ", ".join(f"{md(state)} {n}" for state, n in entry.get("trials", {}).items()) or NOT_RECORDED
            lines.append(f"| {md(stage)} | {entry.get('env_steps', NOT_RECORDED)} | "
                         f"{_hours(entry.get('cpu_hours'))} | {trials} |")
        steps = [e["env_steps"] for e in budget.values() if "env_steps" in e]
        hours = [e["cpu_hours"] for e in budget.values() if "cpu_hours" in e]
        lines.append(f"| total | {sum(steps) if len(steps) == len(budget) else NOT_RECORDED} | "
                     f"{_hours(sum(hours)) if len(hours) == len(budget) else NOT_RECORDED} | |")
    else:
        lines.append(f"- {NOT_RECORDED}")
    lines += ["", "## Seeds", "", f"- tuning seeds: {_seeds(card.get('tuning_seeds'))}",
              f"- test seeds: {_seeds(card.get('test_seeds'))}", "", "## Incumbents", ""]
    incumbents = card.get("incumbents")
    if incumbents:
        for method, config in incumbents.items():
            lines.append(f"- {md(method)}: " + ", ".join(f"{code(k)} = {md(v)}" for k, v in config.items()))
    else:
        lines.append(f"- {NOT_RECORDED}")
    lines += ["", "## Software", "", f"- git revision: {code(card.get('git_revision', NOT_RECORDED))}"]
    versions = card.get("versions")
    lines += ([f"- {md(name)} {md(version)}" for name, version in versions.items()] if versions
              else [f"- packages: {NOT_RECORDED}"])
    damaged = card.get("damaged_run_records")
    if damaged:
        lines += ["", f"## Damaged run records ({len(damaged)} done cells; their revision and versions are not "
                  "counted above)", ""]
        lines += [f"- {md(text)}" for text in damaged]
    return "\n".join(lines) + "\n"


def _hours(value) -> str:
    return NOT_RECORDED if value is None else f"{value:.3g}"
