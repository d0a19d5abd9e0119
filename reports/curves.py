"""Learning curves: per-episode mean task reward over env steps, mean +- band per method.

Input: `{method: [curve DataFrame per seed]}`, each curve as `hpo.agents.training` writes it (one row per
finished training episode; `step` = env steps done when the episode ended, `reward_task` = its
per-step mean task reward, gamma 0 and no SEC penalties). Runs of unequal length (a run still
going, or one that stopped) are put on one common step grid by linear interpolation inside each
run's own step range and left out only where they have no data; the lower panel shows how many
runs cover each grid point and the caption says which runs end early.
"""
from __future__ import annotations

import warnings
from typing import Literal, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats

from envs.errors import InputError
from reports.figures import CaptionedFigure, Figure, Missing, method_colours
from reports.stats import N_RESAMPLES

Band = Literal["std", "sem", "bootstrap"]
BANDS: tuple[str, ...] = ("std", "sem", "bootstrap")
_BAND_TEXT = {"std": "+- 1 standard deviation over runs", "sem": "+- 1 standard error of the mean",
              "bootstrap": f"bootstrap 95 % CI of the mean (percentile, {N_RESAMPLES} resamples)"}


def _check_band(band: str) -> None:
    if band not in BANDS:
        raise InputError(f"band = {band!r}; choose one of {', '.join(BANDS)}")


def common_step_grid(curves_by_method: Mapping[str, Sequence[pd.DataFrame]], points: int = 200) -> np.ndarray:
    """`points` evenly spaced env steps from the earliest first episode end to the latest last one."""
    if points < 2:
        raise InputError(f"points = {points}: the step grid needs at least 2 points")
    steps = [c["step"].to_numpy() for runs in curves_by_method.values() for c in runs if len(c)]
    if not steps:
        raise InputError("learning curves: no run has a finished episode")
    return np.linspace(min(s[0] for s in steps), max(s[-1] for s in steps), points)


def align_on_grid(curves: Sequence[pd.DataFrame], grid: np.ndarray, y: str = "reward_task") -> np.ndarray:
    """(runs, grid points): each run interpolated on `grid` inside [its first step, its last step],
    NaN outside it (a run says nothing about steps it has not reached)."""
    aligned = np.full((len(curves), len(grid)), np.nan)
    for j, curve in enumerate(curves):
        if not len(curve):
            continue
        step, value = curve["step"].to_numpy(float), curve[y].to_numpy(float)
        inside = (grid >= step[0]) & (grid <= step[-1])
        aligned[j, inside] = np.interp(grid[inside], step, value)
    return aligned


def mean_and_band(aligned: np.ndarray, band: Band = "std",
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per grid point over the runs covering it: (mean, band low, band high, runs covering).
    The band is NaN where fewer than 2 runs cover a point (no spread to show)."""
    _check_band(band)
    covering = np.isfinite(aligned).sum(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no run covers that point
        mean = np.nanmean(aligned, axis=0)
        low, high = np.full(len(mean), np.nan), np.full(len(mean), np.nan)
        spread = covering >= 2
        if band in ("std", "sem"):
            half = np.nanstd(aligned, axis=0, ddof=1)
            if band == "sem":
                half = half / np.sqrt(covering)
            low[spread], high[spread] = (mean - half)[spread], (mean + half)[spread]
        else:
            # columns covered by the same runs are resampled together (one bootstrap call per set)
            patterns = np.isfinite(aligned).T
            for pattern in np.unique(patterns[spread], axis=0):
                columns = spread & (patterns == pattern).all(axis=1)
                ci = stats.bootstrap((aligned[pattern][:, columns],), np.mean, axis=0, n_resamples=N_RESAMPLES,
                                     method="percentile", rng=np.random.default_rng(seed)).confidence_interval
                low[columns], high[columns] = ci.low, ci.high
    return mean, low, high, covering


def learning_curve_figure(curves_by_method: Mapping[str, Sequence[pd.DataFrame]], *, band: Band = "std",
                          points: int = 200, y: str = "reward_task", title: str = "",
                          seed: int = 0) -> CaptionedFigure | Missing:
    """Mean +- band of `y` per method over env steps, with n (runs with a finished episode) in the
    legend; lower panel: runs per grid point. `seed` seeds the bootstrap band. Missing while no
    run has finished an episode."""
    _check_band(band)
    for method, runs in curves_by_method.items():
        for curve in runs:
            absent = {"step", y} - set(curve.columns)
            if absent:
                raise InputError(f"learning curve of {method}: column(s) {', '.join(sorted(absent))} missing")
            if not np.all(np.diff(curve["step"].to_numpy()) > 0):
                raise InputError(f"learning curve of {method}: step must increase from episode to episode")
    if not any(len(c) for runs in curves_by_method.values() for c in runs):
        return Missing(f"no run of {', '.join(curves_by_method)} has finished a training episode yet")
    grid = common_step_grid(curves_by_method, points)
    colours = method_colours(curves_by_method)
    figure = Figure(figsize=(7, 5))
    top, bottom = figure.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    notes = []
    for method, runs in curves_by_method.items():
        aligned = align_on_grid(runs, grid, y)
        mean, low, high, covering = mean_and_band(aligned, band, seed)
        finished = [c for c in runs if len(c)]
        top.plot(grid, mean, color=colours[method], label=f"{method} (n = {len(finished)})")
        top.fill_between(grid, low, high, color=colours[method], alpha=0.25, linewidth=0, label=f"_{method} band")
        bottom.step(grid, covering, where="mid", color=colours[method], label=method)
        notes.append(_coverage_note(method, runs, finished))
    top.set_ylabel("mean task reward per episode")
    top.set_title(title)
    top.legend(loc="lower right")
    bottom.set_xlabel("env step")
    bottom.set_ylabel("runs")
    bottom.set_ylim(0, max(len(r) for r in curves_by_method.values()) + 0.5)
    caption = (f"Learning curves: mean per-episode task reward (gamma = 0, no SEC penalties) over the runs of "
               f"each method, band {_BAND_TEXT[band]}. Runs are interpolated on a common grid of {points} steps "
               f"inside their own step range; the lower panel counts the runs covering each point. "
               + " ".join(notes))
    return CaptionedFigure(figure, caption)


def _coverage_note(method: str, runs, finished) -> str:
    note = f"{method}: {len(runs)} runs"
    if len(finished) < len(runs):
        note += f", {len(runs) - len(finished)} without a finished episode"
    ends = sorted(int(c["step"].iloc[-1]) for c in finished)
    early = [e for e in ends if e < ends[-1]] if ends else []
    if early:
        note += f"; {len(early)} end before its longest ({ends[-1]} steps), the shortest at {ends[0]} steps"
    elif ends:
        note += f", all to {ends[-1]} steps"
    return note + "."
