"""Figures of one HPO study (optuna.visualization.matplotlib) and of the configurations a sweep
re-validated: their tuning score against the scores of fresh test seeds.

The study figures take an `optuna.Study` opened by `hpo.execution.storage`; each returns a `Missing` with
the reason where the study cannot show it yet (too few complete trials, no intermediate values).
"""
from __future__ import annotations

import warnings
from collections import Counter

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import optuna
import pandas as pd
from optuna.visualization import matplotlib as optuna_plots
from scipy import stats

from envs.errors import InputError
from reports.figures import CaptionedFigure, Figure, Missing


def _detached(axes) -> plt.Figure:
    """Optuna draws through pyplot; release the figure from pyplot's manager (it stays usable)."""
    figure = np.ravel(axes)[0].figure
    plt.close(figure)
    return figure


def _complete(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))


def study_figures(study: optuna.Study) -> dict[str, CaptionedFigure | Missing]:
    """{name: figure or why not} for optimisation history, parameter importances (optuna's default
    PED-ANOVA: deterministic, no scikit-learn), parallel coordinates and intermediate values."""
    complete = _complete(study)
    trials = study.get_trials(deepcopy=False)
    counts = ", ".join(f"{state} {n}" for state, n in
                       sorted(Counter(t.state.name.lower() for t in trials).items())) or "no trials"
    about = f"Study {study.study_name} ({counts})."
    few = Missing(f"needs at least 2 complete trials; {study.study_name} has {len(complete)}")
    # optuna's plots switch pyplot to the ggplot style globally; rc_context puts the style back
    with warnings.catch_warnings(), matplotlib.rc_context():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        out: dict[str, CaptionedFigure | Missing] = {}
        out["optimisation history"] = (
            CaptionedFigure(_detached(optuna_plots.plot_optimization_history(study)),
                            f"Objective value of each complete trial and the best so far. {about}")
            if complete else Missing(f"needs a complete trial; {study.study_name} has none"))
        if len(complete) >= 2:
            try:
                out["parameter importances"] = CaptionedFigure(
                    _detached(optuna_plots.plot_param_importances(study)),
                    f"PED-ANOVA importance of each hyperparameter for the objective. {about}")
            except (ValueError, RuntimeError) as error:  # e.g. no parameter varies across the trials
                out["parameter importances"] = Missing(f"optuna could not rate importances: {error}")
            out["parallel coordinates"] = CaptionedFigure(
                _detached(optuna_plots.plot_parallel_coordinate(study)),
                f"Hyperparameters of each complete trial, coloured by objective value. {about}")
        else:
            out["parameter importances"] = out["parallel coordinates"] = few
        reported = [t for t in trials if t.intermediate_values]
        out["intermediate values"] = (
            CaptionedFigure(_detached(optuna_plots.plot_intermediate_values(study)),
                            f"Intermediate objective values reported to the pruner ({len(reported)} trials, "
                            f"pruned ones included). {about}")
            if reported else Missing(f"no trial of {study.study_name} reported intermediate values"))
    return out


def tuning_vs_test_figure(scores: pd.DataFrame) -> CaptionedFigure:
    """Re-validated configurations: x = the trial's tuning score, y = each fresh test seed's score
    (columns trial, tuning_score, test_score; one row per test seed), the seeds' mean marked."""
    absent = {"trial", "tuning_score", "test_score"} - set(scores.columns)
    if absent:
        raise InputError(f"tuning vs test scores: column(s) {', '.join(sorted(absent))} missing")
    scored = scores.dropna(subset=["test_score"])
    if scored.empty:
        raise InputError("tuning vs test scores: no test seed has a score")
    per_trial = scored.groupby("trial").agg(tuning=("tuning_score", "first"), test=("test_score", "mean"),
                                            seeds=("test_score", "size"))
    figure = Figure(figsize=(5, 4.5))
    axes = figure.subplots()
    axes.scatter(scored["tuning_score"], scored["test_score"], s=12, alpha=0.5, label=f"test seeds (n = {len(scored)})")
    axes.scatter(per_trial["tuning"], per_trial["test"], marker="D", color="k",
                 label=f"mean over seeds ({len(per_trial)} configurations)")
    values = np.concatenate([scored["tuning_score"], scored["test_score"]])
    axes.plot([values.min(), values.max()], [values.min(), values.max()], color="grey", linestyle="--",
              linewidth=1, label="test = tuning")
    axes.set_xlabel("tuning score (HPO trial)")
    axes.set_ylabel("test-seed score")
    axes.legend(loc="best", fontsize=8)
    if len(per_trial) >= 3:
        rho, p = stats.spearmanr(per_trial["tuning"], per_trial["test"])
        rank = f"Spearman rank correlation of tuning score and mean test score: {rho:.3g} (p = {p:.3g})."
    else:
        rank = f"Rank correlation: n/a (needs 3 configurations, got {len(per_trial)})."
    failed = len(scores) - len(scored)
    caption = ("Tuning score of each re-validated configuration against its scores on fresh test seeds; points "
               "below the dashed line did worse than during tuning. " + rank
               + (f" {failed} test seed(s) without a score (failed)." if failed else ""))
    return CaptionedFigure(figure, caption)
