"""Report figures, checked on the matplotlib objects: series, labels, legends, captions."""
import matplotlib
import numpy as np
import optuna
import pandas as pd
import pytest
from matplotlib import cbook
from matplotlib.collections import PathCollection, PolyCollection
from scipy import stats

from envs.errors import InputError
from envs.registry import get_benchmark
from reports import boxplots, curves, study_figures, timeseries
from reports.figures import Missing, save_figure


def linear_curve(episodes: int, slope: float, offset: float, episode_steps: int = 1000) -> pd.DataFrame:
    step = np.arange(1, episodes + 1) * episode_steps
    return pd.DataFrame({"episode": np.arange(1, episodes + 1), "step": step, "length": episode_steps,
                         "reward_task": offset + slope * step})


def legend_texts(axes) -> list[str]:
    return [t.get_text() for t in axes.get_legend().get_texts()]


# ---- learning curves


def test_runs_of_unequal_length_are_interpolated_inside_their_range_and_nan_beyond_it():
    long, short = linear_curve(30, 1e-5, -1.0), linear_curve(10, 2e-5, -0.5, episode_steps=1500)
    grid = np.linspace(1000, 30000, 59)
    aligned = curves.align_on_grid([long, short], grid)
    # a linear curve is reproduced exactly by linear interpolation
    np.testing.assert_allclose(aligned[0], -1.0 + 1e-5 * grid)
    inside = (grid >= 1500) & (grid <= 15000)
    np.testing.assert_allclose(aligned[1, inside], -0.5 + 2e-5 * grid[inside])
    assert np.isnan(aligned[1, ~inside]).all()
    _, _, _, covering = curves.mean_and_band(aligned, "std")
    np.testing.assert_array_equal(covering, 1 + inside)


@pytest.mark.parametrize("band", ["std", "sem"])
def test_std_and_sem_bands_are_the_spread_of_the_covering_runs(band):
    rng = np.random.default_rng(1)
    aligned = rng.normal(size=(5, 12))
    aligned[3:, 8:] = np.nan
    mean, low, high, covering = curves.mean_and_band(aligned, band)
    for j in range(12):
        column = aligned[:, j][np.isfinite(aligned[:, j])]
        half = column.std(ddof=1) / (np.sqrt(len(column)) if band == "sem" else 1)
        assert covering[j] == len(column)
        assert mean[j] == pytest.approx(column.mean())
        assert (low[j], high[j]) == pytest.approx((column.mean() - half, column.mean() + half))


def test_bootstrap_band_is_scipys_ci_of_the_mean_per_point_and_has_no_band_for_one_run():
    rng = np.random.default_rng(2)
    aligned = rng.normal(size=(6, 5))
    aligned[1:, 4] = np.nan                            # one run covers the last point
    mean, low, high, _ = curves.mean_and_band(aligned, "bootstrap", seed=7)
    for j in range(4):
        direct = stats.bootstrap((aligned[:, j],), np.mean, n_resamples=2000, method="percentile",
                                 rng=np.random.default_rng(7)).confidence_interval
        assert (low[j], high[j]) == pytest.approx((direct.low, direct.high))
        assert low[j] < mean[j] < high[j]
    assert mean[4] == aligned[0, 4] and np.isnan(low[4]) and np.isnan(high[4])


def test_learning_curve_figure_shows_each_method_with_n_a_band_and_the_run_coverage():
    runs = {"sec-ddpg": [linear_curve(30, 1e-5, -1.0), linear_curve(20, 1e-5, -0.9), linear_curve(0, 0, 0)],
            "ddpg": [linear_curve(30, 2e-5, -1.2), linear_curve(30, 2e-5, -1.1)]}
    made = curves.learning_curve_figure(runs, band="sem", points=50)
    top, bottom = made.figure.axes
    assert [line.get_label() for line in top.get_lines()] == ["sec-ddpg (n = 2)", "ddpg (n = 2)"]
    assert legend_texts(top) == ["sec-ddpg (n = 2)", "ddpg (n = 2)"]
    assert sum(isinstance(c, PolyCollection) for c in top.collections) == 2
    assert top.get_ylabel() == "mean task reward per episode" and bottom.get_xlabel() == "env step"
    grid = top.get_lines()[1].get_xdata()
    np.testing.assert_allclose(top.get_lines()[1].get_ydata(), -1.15 + 2e-5 * grid)
    sec_coverage = bottom.get_lines()[0].get_ydata()
    assert sec_coverage.max() == 2 and sec_coverage[-1] == 1      # the 20-episode run ends early
    assert "1 without a finished episode" in made.caption
    assert "1 end before its longest (30000 steps), the shortest at 20000 steps" in made.caption
    assert "standard error" in made.caption


def test_learning_curves_refuse_an_unknown_band_and_a_curve_without_the_reward_column():
    runs = {"ddpg": [linear_curve(5, 0, -1)]}
    with pytest.raises(InputError, match="band = 'iqr'"):
        curves.learning_curve_figure(runs, band="iqr")
    with pytest.raises(InputError, match="reward_task"):
        curves.learning_curve_figure({"ddpg": [linear_curve(5, 0, -1).drop(columns="reward_task")]})
    with pytest.raises(InputError, match="step must increase"):
        curves.learning_curve_figure({"ddpg": [linear_curve(5, 0, -1).iloc[::-1]]})
    assert curves.learning_curve_figure({"ddpg": [linear_curve(0, 0, 0)]}) == Missing(
        "no run of ddpg has finished a training episode yet")


# ---- box plots


def seed_results(rng=np.random.default_rng(3)) -> pd.DataFrame:
    rows = []
    for method, centre in (("sec-ddpg", -0.03), ("ddpg", -0.055)):
        for seed in range(10):
            rows.append({"method": method, "seed": seed, "test_case": "validation",
                         "mean_reward": centre - abs(rng.normal(0, 0.004))})
    results = pd.DataFrame(rows)
    results.loc[(results.method == "sec-ddpg") & (results.seed.isin([8, 9])), "mean_reward"] = [-0.8, -1.4]
    results.loc[(results.method == "ddpg") & (results.seed == 4), "mean_reward"] = np.nan   # failed
    return results


def test_box_plot_crops_to_the_whiskers_and_counts_every_point_beyond_it():
    results = seed_results()
    made = boxplots.metric_boxplot(results, test_case="validation", pi=-0.0332)
    axes = made.figure.axes[0]
    low, high = axes.get_ylim()
    for method in ("sec-ddpg", "ddpg"):
        values = results.loc[results.method == method, "mean_reward"].dropna().to_numpy()
        whiskers = cbook.boxplot_stats(values, whis=1.5)[0]
        assert low <= whiskers["whislo"] and whiskers["whishi"] <= high
    points = {c.get_label(): c.get_offsets()[:, 1] for c in axes.collections if isinstance(c, PathCollection)}
    assert set(points) == {"sec-ddpg (n = 10)", "ddpg (n = 9)"}
    shown_sec = points["sec-ddpg (n = 10)"]
    assert len(shown_sec) == 8 and np.all((shown_sec >= low) & (shown_sec <= high))
    assert len(points["ddpg (n = 9)"]) == 9
    assert "sec-ddpg: 2 of 10 below the shown range (most extreme -1.4)" in made.caption
    assert "ddpg: 1 seed(s) without a value (failed)" in made.caption
    assert "2 below" in [t.get_text() for t in axes.texts]
    pi_lines = [line for line in axes.get_lines() if line.get_label() == "PI"]
    assert len(pi_lines) == 1 and pi_lines[0].get_ydata()[0] == -0.0332
    assert [t.get_text() for t in axes.get_xticklabels()] == ["sec-ddpg", "ddpg"]
    assert axes.get_ylabel() == "mean_reward" and "PI" in legend_texts(axes)


def test_box_plot_of_a_test_case_without_any_value_is_missing_with_the_reason():
    results = seed_results().assign(mean_reward=np.nan)
    assert boxplots.metric_boxplot(results, test_case="validation") == Missing(
        "no seed of sec-ddpg, ddpg has a mean_reward value on validation")


def test_steady_state_box_plot_has_one_box_of_block_points_per_controller():
    rng = np.random.default_rng(4)
    blocks = {"best SEC-DDPG (seed 3)": rng.normal(-0.027, 0.001, 20), "best DDPG (seed 1)": rng.normal(-0.05, 0.004,
                                                                                                        20),
              "PI": rng.normal(-0.0276, 0.0005, 20)}
    made = boxplots.steady_state_boxplot(blocks)
    axes = made.figure.axes[0]
    assert [t.get_text() for t in axes.get_xticklabels()] == list(blocks)
    counts = [len(c.get_offsets()) for c in axes.collections if isinstance(c, PathCollection)]
    shown_and_beyond = sum(counts) + sum(int(t.get_text().split()[0]) for t in axes.texts)
    assert shown_and_beyond == 60
    assert f"PI: 20 blocks, mean {blocks['PI'].mean():.4g}" in made.caption


# ---- time series


def trace(controller_offset: float, steps: int = 300) -> pd.DataFrame:
    step = np.arange(1, steps + 1)
    frame = pd.DataFrame({"episode": 0, "step": step})
    for axis, level in zip("dq0", (230.0, 0.0, 0.0)):
        frame[f"v_ref_{axis}"] = np.where(step > 150, level * 1.1, level)
        frame[f"v_{axis}"] = frame[f"v_ref_{axis}"] + controller_offset
    second_episode = frame.assign(episode=1, v_d=-1.0)
    return pd.concat([frame, second_episode], ignore_index=True)


GRID_SIGNALS = get_benchmark("grid").tracked_signals     # v_d, v_q, v_0 with v_ref_* in V


def test_time_series_show_every_signal_and_its_dotted_reference_per_controller_and_window():
    traces = {"best SEC-DDPG": trace(0.5), "best DDPG": trace(-3.0), "PI": trace(1.0)}
    windows = {"load step 1": (100, 200), "load step 2": (200, 260)}
    made = timeseries.timeseries_figure(traces, GRID_SIGNALS, windows)
    axes = np.reshape(made.figure.axes, (3, 2))
    for row, (label, frame) in enumerate(traces.items()):
        assert axes[row][0].get_ylabel() == f"{label}\n[V]"
        for column, (start, stop) in enumerate(windows.values()):
            lines = {line.get_label(): line for line in axes[row][column].get_lines()}
            assert set(lines) == {"v_d", "v_q", "v_0", "v_ref_d (reference)", "v_ref_q (reference)",
                                  "v_ref_0 (reference)"}
            expected = frame[(frame.episode == 0) & (frame.step > start) & (frame.step <= stop)]
            np.testing.assert_array_equal(lines["v_d"].get_xdata(), np.arange(start + 1, stop + 1))
            np.testing.assert_array_equal(lines["v_d"].get_ydata(), expected["v_d"])
            assert lines["v_ref_d (reference)"].get_linestyle() == ":"
    assert [axes[0][j].get_title() for j in range(2)] == list(windows)
    assert [t.get_text() for t in made.figure.legends[0].get_texts()] == ["v_d", "v_q", "v_0", "reference"]
    assert "load step 1 = steps 101..200" in made.caption


def test_time_series_refuse_a_trace_without_a_signal_column_and_an_empty_window():
    with pytest.raises(InputError, match="trace of PI: column\\(s\\) v_ref_0 missing"):
        timeseries.timeseries_figure({"PI": trace(0).drop(columns="v_ref_0")}, GRID_SIGNALS, {"w": (0, 10)})
    with pytest.raises(InputError, match="no step in window late"):
        timeseries.timeseries_figure({"PI": trace(0)}, GRID_SIGNALS, {"late": (400, 500)})


# ---- study figures


def make_study(trials: int, report: bool = True) -> optuna.Study:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="tiny", direction="maximize", sampler=optuna.samplers.RandomSampler(seed=0))

    def objective(trial):
        lr, layers = trial.suggest_float("learning_rate", 1e-4, 1e-2, log=True), trial.suggest_int("layers", 1, 3)
        if report:
            for k in range(3):
                trial.report(-1.0 / (k + 1) - lr, k)
        return -lr * layers
    study.optimize(objective, n_trials=trials)
    return study


@pytest.mark.slow
def test_study_figures_are_made_from_a_study_with_complete_trials_and_leave_the_style_alone(tmp_path):
    style = dict(matplotlib.rcParams)
    made = study_figures.study_figures(make_study(8))
    assert dict(matplotlib.rcParams) == style
    assert list(made) == ["optimisation history", "parameter importances", "parallel coordinates",
                          "intermediate values"]
    for name, item in made.items():
        assert not isinstance(item, Missing), name
        assert "Study tiny (complete 8)" in item.caption
        png, pdf = save_figure(item.figure, tmp_path / name.replace(" ", "_"))
        assert png.stat().st_size > 0 and pdf.read_bytes().startswith(b"%PDF")
    history = made["optimisation history"].figure.axes[0]
    assert history.get_xlabel() == "Trial"
    assert len(made["intermediate values"].figure.axes[0].get_lines()) == 8


def test_study_figures_say_why_not_when_the_study_is_too_small():
    made = study_figures.study_figures(make_study(1, report=False))
    assert not isinstance(made["optimisation history"], Missing)
    assert made["parameter importances"] == Missing("needs at least 2 complete trials; tiny has 1")
    assert made["parallel coordinates"] == made["parameter importances"]
    assert made["intermediate values"] == Missing("no trial of tiny reported intermediate values")


def test_tuning_vs_test_scatter_has_every_seed_and_each_configurations_mean():
    scores = pd.DataFrame({"trial": np.repeat([3, 7, 9, 12], 3), "tuning_score": np.repeat([-0.03, -0.04, -0.05,
                                                                                            -0.02], 3),
                           "test_score": [-0.031, -0.04, -0.05, -0.041, -0.045, np.nan, -0.06, -0.052, -0.07, -0.02,
                                          -0.03, -0.025]})
    made = study_figures.tuning_vs_test_figure(scores)
    axes = made.figure.axes[0]
    seeds, means = [c.get_offsets() for c in axes.collections]
    scored = scores.dropna()
    np.testing.assert_allclose(seeds, scored[["tuning_score", "test_score"]].to_numpy())
    per_trial = scored.groupby("trial").agg(tuning=("tuning_score", "first"), test=("test_score", "mean"))
    np.testing.assert_allclose(means, per_trial.to_numpy())
    rho = stats.spearmanr(per_trial["tuning"], per_trial["test"]).statistic
    assert f"Spearman rank correlation of tuning score and mean test score: {rho:.3g}" in made.caption
    assert "1 test seed(s) without a score (failed)" in made.caption
    assert legend_texts(axes) == ["test seeds (n = 11)", "mean over seeds (4 configurations)", "test = tuning"]
    assert axes.get_xlabel() == "tuning score (HPO trial)" and axes.get_ylabel() == "test-seed score"


def test_time_series_of_a_signal_without_reference_such_as_an_integrator_state():
    frame = trace(0.0).assign(integrator_d=np.linspace(0, 1, 600), integrator_q=0.2)
    signals = [("integrator_d", None, "1"), ("integrator_q", None, "1")]
    made = timeseries.timeseries_figure({"worst SEC seed": frame}, signals, {"steady state": (0, 300)})
    axes = made.figure.axes[0]
    assert [line.get_label() for line in axes.get_lines()] == ["integrator_d", "integrator_q"]
    assert [t.get_text() for t in made.figure.legends[0].get_texts()] == ["integrator_d", "integrator_q"]
    assert "reference" not in made.caption
