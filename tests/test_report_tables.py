"""Seed statistics and result tables: every expected cell, numbers equal to a direct computation."""
import numpy as np
import pandas as pd
import pytest
from scipy import stats as scipy_stats

from envs.errors import InputError
from reports import stats, tables

PI = {"validation": -0.0332, "steady-state": -0.0276}


def sweep_results() -> pd.DataFrame:
    """Two methods x 8 seeds x 2 test cases; SEC seed 6 failed everywhere, DDPG seed 2 on one case;
    the frame is shuffled so that pairing by seed cannot rely on row order."""
    rng = np.random.default_rng(11)
    rows = []
    for method, centre in (("sec-ddpg", -0.03), ("ddpg", -0.052)):
        for seed in range(8):
            for case in ("validation", "steady-state"):
                rows.append({"method": method, "seed": seed, "test_case": case,
                             "mean_reward": centre - abs(rng.normal(0, 0.01)),
                             "mean_reward_noise_free": centre / 3 - abs(rng.normal(0, 0.003))})
    results = pd.DataFrame(rows)
    results.loc[(results.method == "sec-ddpg") & (results.seed == 6), ["mean_reward",
                                                                       "mean_reward_noise_free"]] = np.nan
    results.loc[(results.method == "ddpg") & (results.seed == 2) & (results.test_case == "steady-state"),
                "mean_reward"] = np.nan
    results.loc[(results.method == "sec-ddpg") & (results.seed == 1) & (results.test_case == "validation"),
                "mean_reward"] = -0.5
    return results.sample(frac=1.0, random_state=0).reset_index(drop=True)


def values(results, method, case, metric="mean_reward") -> pd.Series:
    rows = results[(results.method == method) & (results.test_case == case)]
    return rows.set_index("seed")[metric].dropna().sort_index()


def test_seed_statistics_has_every_row_and_column_and_the_direct_numbers():
    results = sweep_results()
    made = tables.seed_statistics(results, PI, failure_factor=1.5, methods=["sec-ddpg", "ddpg", "td3"],
                                  test_cases=["validation", "steady-state"], seed=5)
    table = made.table
    assert list(table.index) == [(c, m) for c in ("validation", "steady-state") for m in ("sec-ddpg", "ddpg", "td3")]
    assert list(table.columns) == ["seeds", "failed or missing", "median", "IQR q25", "IQR q75", "IQM",
                                   "IQM 95% CI low", "IQM 95% CI high", "failure rate (below 1.5 x PI)"]
    for case in ("validation", "steady-state"):
        for method in ("sec-ddpg", "ddpg"):
            x = values(results, method, case).to_numpy()
            row = table.loc[(case, method)]
            assert row["seeds"] == len(x) and row["failed or missing"] == 8 - len(x)
            assert row["median"] == pytest.approx(np.median(x))
            assert (row["IQR q25"], row["IQR q75"]) == pytest.approx(tuple(np.percentile(x, [25, 75])))
            assert row["IQM"] == pytest.approx(scipy_stats.trim_mean(x, 0.25))
            ci = scipy_stats.bootstrap((x,), lambda s, axis: scipy_stats.trim_mean(s, 0.25, axis=axis),
                                       n_resamples=2000,
                                       method="percentile", rng=np.random.default_rng(5)).confidence_interval
            assert (row["IQM 95% CI low"], row["IQM 95% CI high"]) == pytest.approx((ci.low, ci.high))
            assert row["failure rate (below 1.5 x PI)"] == pytest.approx(np.mean(x < 1.5 * PI[case]))
    absent = table.loc[("validation", "td3")]
    assert absent["seeds"] == 0 and absent["median"] == absent["IQM 95% CI low"] == "n/a (no finished seed)"
    assert "1.5 times the PI" in made.caption


def test_the_iqm_bootstrap_is_stratified_each_resample_keeps_each_strata_size():
    # strata of 4 zeros and 4 ones: every stratified resample pools 4 + 4 values, IQM 0.5 always;
    # pooling before resampling would let the IQM move
    assert stats.interquartile_mean_ci([np.zeros(4), np.ones(4)]) == (0.5, 0.5)
    assert stats.interquartile_mean_ci([np.zeros(4)]) == (0.0, 0.0)
    assert stats.interquartile_mean_ci([np.array([1.0])]) is None


def test_sec_vs_ddpg_improvement_pairing_by_seed_and_mann_whitney_equal_direct_computations():
    results = sweep_results()
    made = tables.sec_vs_ddpg(results, seed=3)
    table = made.table
    assert list(table.index) == list(dict.fromkeys(results.test_case))
    for case in ("validation", "steady-state"):
        sec, ddpg = values(results, "sec-ddpg", case), values(results, "ddpg", case)
        row = table.loc[case]
        expected = 100 * (1 - scipy_stats.trim_mean(sec, 0.25) / scipy_stats.trim_mean(ddpg, 0.25))
        assert row["IQM improvement (%)"] == pytest.approx(expected)
        assert row["95% CI low"] < expected < row["95% CI high"]
        common = sorted(set(sec.index) & set(ddpg.index))
        assert row["pairs"] == len(common)
        assert row["P(SEC beats DDPG)"] == pytest.approx(np.mean([sec[s] > ddpg[s] for s in common]))
        assert row["Mann-Whitney U p"] == pytest.approx(scipy_stats.mannwhitneyu(sec, ddpg).pvalue)


def test_the_improvement_is_the_error_reduction_not_the_papers_ratio():
    assert stats.improvement_percent(-0.0273, -0.0528) == pytest.approx(100 * (0.0528 - 0.0273) / 0.0528)
    assert stats.improvement_percent(-0.0273, -0.0528) == pytest.approx(48.3, abs=0.05)
    with pytest.raises(InputError, match="negative reward"):
        stats.improvement_percent(-0.1, 0.0)


def test_probability_counts_ties_as_half_and_needs_a_common_seed():
    sec = pd.Series([-1.0, -2.0, -3.0, -4.0], index=[0, 1, 2, 3])
    ddpg = pd.Series([-1.0, -1.0, -5.0], index=[0, 1, 2])
    p, pairs, _ = stats.probability_sec_beats_ddpg(sec, ddpg)
    assert (p, pairs) == (pytest.approx((0.5 + 0 + 1) / 3), 3)
    assert stats.probability_sec_beats_ddpg(sec, pd.Series([-1.0], index=[9])) is None


def test_paper_table_reports_the_best_seed_on_the_selection_case_everywhere():
    results = sweep_results()
    made = tables.paper_table(results, PI, selection_case="validation", test_cases=["validation", "steady-state",
                                                                                    "load-steps"])
    table = made.table
    assert list(table.columns) == ["best SEC", "best DDPG", "PI", "best SEC over best DDPG (%)"]
    assert list(table.index) == ["validation", "steady-state", "load-steps"]
    for case in ("validation", "steady-state"):
        sec, ddpg = table.loc[case, "best SEC"], table.loc[case, "best DDPG"]
        assert table.loc[case, "best SEC over best DDPG (%)"] == pytest.approx(100 * (ddpg - sec) / ddpg)
    assert table.loc["load-steps", "best SEC over best DDPG (%)"] == "n/a (a best agent has no result)"
    for column, method in (("best SEC", "sec-ddpg"), ("best DDPG", "ddpg")):
        best = values(results, method, "validation").idxmax()
        assert f"{method}: seed {best}" in made.caption
        for case in ("validation", "steady-state"):
            assert table.loc[case, column] == values(results, method, case)[best]
        assert table.loc["load-steps", column] == f"n/a (seed {best} has no load-steps result)"
    assert table.loc["validation", "PI"] == PI["validation"] and table.loc["load-steps", "PI"] == "n/a (no PI result)"


def test_a_method_without_any_finished_seed_gets_reasons_not_nan_in_every_format(tmp_path):
    results = sweep_results()
    results.loc[results.method == "ddpg", "mean_reward"] = np.nan
    written = []
    for name, made in {"stats": tables.seed_statistics(results, PI), "versus": tables.sec_vs_ddpg(results),
                       "paper": tables.paper_table(results, PI, selection_case="validation")}.items():
        assert not made.table.isna().any().any(), name
        written += tables.write_table(made.table, tmp_path / name)
    for path in written:
        text = path.read_text()
        assert "nan" not in text.lower().replace("n/a", ""), path.name
        assert "no finished seed" in text, path.name


def test_results_without_the_metric_or_with_a_seed_twice_are_refused():
    results = sweep_results()
    with pytest.raises(InputError, match="metric 'rms_error'"):
        tables.seed_statistics(results, PI, metric="rms_error")
    with pytest.raises(InputError, match="appears twice"):
        tables.sec_vs_ddpg(pd.concat([results, results.iloc[:1]]))
    with pytest.raises(InputError, match="failure factor"):
        stats.failure_rate([-0.1], -0.03, 0.5)


def test_write_table_gives_csv_at_full_precision_and_markdown_and_booktabs_latex(tmp_path):
    table = pd.DataFrame({"mean_reward": [-0.0274449123, np.nan], "share_%": [0.25, 1.0]},
                         index=pd.Index(["steady_state", "validation"], name="test case"))
    files = tables.write_table(table, tmp_path / "sub" / "t", absent="n/a (not run)")
    back = pd.read_csv(files.csv, index_col=0)
    assert back.loc["steady_state", "mean_reward"] == "-0.0274449123" and back.loc["validation",
                                                                                   "mean_reward"] == "n/a (not run)"
    markdown = files.markdown.read_text()
    assert "-0.027445" in markdown and "n/a (not run)" in markdown
    latex = files.latex.read_text()
    for rule in ("\\toprule", "\\midrule", "\\bottomrule"):
        assert rule in latex
    assert "share\\_\\%" in latex and "steady\\_state & -0.027445 & 0.25" in latex


def test_paper_table_puts_the_papers_numbers_beside_ours_where_they_are_comparable():
    made = tables.paper_table(sweep_results(), PI, selection_case="validation",
                              test_cases=["validation", "steady-state", "hpo"], paper=tables.PAPER_RESULTS["grid"])
    table = made.table
    assert list(table.columns) == ["best SEC", "best DDPG", "PI", "best SEC over best DDPG (%)",
                                   "paper SEC", "paper DDPG", "paper PI"]
    assert tuple(table.loc["steady-state", ["paper SEC", "paper DDPG", "paper PI"]]) == (-0.0273, -0.0528, -0.0276)
    assert table.loc["hpo", "paper PI"] == "n/a (not comparable with the paper)"
