"""Box plots: the per-seed metric of each method on one test case, and the steady-state blocks of
the best agents and the PI, each box with its individual points overlaid.

The y-range shown is the span of the boxes' whiskers (Tukey's `whisker` x IQR, all boxes and the
PI line together); points beyond it are not hidden silently as in the paper: their count per box
is written at the axis edge and in the caption, with the most extreme value.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from envs.errors import InputError
from reports.figures import CaptionedFigure, Figure, Missing, method_colours


def _whisker_span(values: np.ndarray, whisker: float) -> tuple[float, float]:
    """The data range matplotlib's boxplot whiskers reach (extreme points within whisker x IQR)."""
    q25, q75 = np.percentile(values, [25, 75])
    reach = whisker * (q75 - q25)
    inside = values[(values >= q25 - reach) & (values <= q75 + reach)]
    return float(inside.min()), float(inside.max())


def _box_panel(axes, groups: Mapping[str, np.ndarray], reference: float | None, reference_label: str,
               whisker: float, seed: int) -> list[str]:
    """Boxes + jittered points per group, the reference line, the cropped range; returns caption notes."""
    filled = {label: v for label, v in groups.items() if len(v)}
    colours = method_colours(groups)
    spans = [_whisker_span(v, whisker) for v in filled.values()] + ([(reference,) * 2] if reference is not None else [])
    low, high = min(s[0] for s in spans), max(s[1] for s in spans)
    pad = 0.05 * (high - low) if high > low else max(abs(high), 1e-9) * 0.05
    low, high = low - pad, high + pad
    positions = {label: j + 1 for j, label in enumerate(groups)}
    axes.boxplot(list(filled.values()), positions=[positions[label] for label in filled], whis=whisker,
                 showfliers=False, widths=0.5, medianprops={"color": "k"})
    rng = np.random.default_rng(seed)
    notes = []
    for label, values in groups.items():
        x = positions[label]
        if not len(values):
            axes.text(x, (low + high) / 2, "no value", ha="center", va="center")
            continue
        shown = values[(values >= low) & (values <= high)]
        axes.scatter(x + rng.uniform(-0.15, 0.15, len(shown)), shown, s=12, alpha=0.7, color=colours[label],
                     zorder=3, label=f"{label} (n = {len(values)})")
        below, above = values[values < low], values[values > high]
        for beyond, y, va, word, extreme in ((below, low, "bottom", "below", np.min),
                                              (above, high, "top", "above", np.max)):
            if len(beyond):
                axes.text(x, y, f"{len(beyond)} {word}", ha="center", va=va, fontsize=8, color=colours[label])
                notes.append(f"{label}: {len(beyond)} of {len(values)} {word} the shown range "
                             f"(most extreme {float(extreme(beyond)):.4g})")
    if reference is not None:
        axes.axhline(reference, color="k", linestyle="--", linewidth=1, label=reference_label)
    axes.set_ylim(low, high)
    axes.set_xticks(list(positions.values()), labels=list(groups))
    axes.legend(loc="best", fontsize=8)
    shown_range = f"Shown range [{low:.4g}, {high:.4g}] (whiskers at {whisker:g} x IQR, padded 5 %)"
    return [shown_range + ("; " + "; ".join(notes) + "." if notes else "; no point beyond it.")]


def metric_boxplot(results: pd.DataFrame, *, test_case: str, metric: str = "mean_reward", pi: float | None = None,
                   methods: Sequence[str] | None = None, whisker: float = 1.5,
                   seed: int = 0) -> CaptionedFigure | Missing:
    """Per-seed `metric` of each method on `test_case` (results: columns method, seed, test_case,
    metric; NaN = failed or not evaluated), the PI's value as a dashed line. `seed` seeds the jitter.
    Missing when no seed has a value."""
    absent = {"method", "seed", "test_case", metric} - set(results.columns)
    if absent:
        raise InputError(f"results: column(s) {', '.join(sorted(absent))} missing")
    rows = results[results["test_case"] == test_case]
    methods = list(methods or dict.fromkeys(rows["method"]))
    groups, missing = {}, []
    for method in methods:
        values = rows.loc[rows["method"] == method, metric].to_numpy(float)
        groups[method] = values[np.isfinite(values)]
        if len(groups[method]) < len(values):
            missing.append(f"{method}: {len(values) - len(groups[method])} seed(s) without a value (failed)")
    if not any(len(v) for v in groups.values()):
        return Missing(f"no seed of {', '.join(methods) or 'any method'} has a {metric} value on {test_case}")
    figure = Figure(figsize=(5, 4))
    axes = figure.subplots()
    notes = _box_panel(axes, groups, pi, "PI", whisker, seed)
    axes.set_xlabel("method")
    axes.set_ylabel(metric)
    axes.set_title(test_case)
    counts = ", ".join(f"{m} n = {len(v)}" for m, v in groups.items())
    caption = (f"{metric} per seed on {test_case} ({counts}); boxes: quartiles and whiskers, points: seeds"
               + (", dashed: PI" if pi is not None else "") + ". " + " ".join(notes)
               + (" " + "; ".join(missing) + "." if missing else ""))
    return CaptionedFigure(figure, caption)


def steady_state_boxplot(blocks: Mapping[str, Sequence[float]], *, whisker: float = 1.5, seed: int = 0,
                         title: str = "steady state") -> CaptionedFigure:
    """The paper's steady-state box plot: per controller (e.g. "best SEC-DDPG (seed 3)", "best DDPG
    (seed 7)", "PI") its mean task reward on each steady-state block (20 loads, transient skipped)."""
    groups = {label: np.asarray(values, dtype=float) for label, values in blocks.items()}
    for label, values in groups.items():
        if not len(values) or not np.all(np.isfinite(values)):
            raise InputError(f"steady-state blocks of {label}: need finite block values, got {values}")
    figure = Figure(figsize=(5, 4))
    axes = figure.subplots()
    notes = _box_panel(axes, groups, None, "", whisker, seed)
    axes.set_xlabel("controller")
    axes.set_ylabel("mean task reward per block")
    axes.set_title(title)
    counts = ", ".join(f"{label}: {len(v)} blocks, mean {v.mean():.4g}" for label, v in groups.items() if len(v))
    caption = f"Mean task reward per steady-state block ({counts}); points: blocks. " + " ".join(notes)
    return CaptionedFigure(figure, caption)
