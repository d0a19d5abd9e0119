"""Seed-robust studies: per-seed results, aggregates, pruning across seeds, multiple objectives
and their selection rule, budget accounting, seed pools, bad input.

The cheap problem is the grid PI on a few short episodes of the HPO test case, re-seeded per seed
(new loads, initial states and noise): a multi-seed trial without training. Trials run in this
process through the workers' trial loop (hpo.execution.workers.run_trials), as a worker would run them.
"""
import json
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import yaml
from optuna.trial import TrialState

from envs.grid.pi import GridCascadePI, GridPIGains
from envs.registry import get_benchmark
from hpo.cli.main import main
from hpo.execution import pool, storage, workers
from hpo.studies import definition as study_definition
from hpo.studies import objectives
from hpo.studies import results as study_results
from hpo.studies import store as study_store
from hpo.studies.definition import ObjectiveSpec
from hpo.studies.store import SEED_POOL_ATTR, store_definition

from helpers import LR_FLOOR

PAPER = {"voltage_kp": 0.0, "voltage_ki": 182.0, "current_kp": 0.0308, "current_ki": 13.3584}
# a clearly worse cascade: a weak voltage integrator and a sluggish current loop
DETUNED = {"voltage_kp": 0.0, "voltage_ki": 5.0, "current_kp": 0.003, "current_ki": 1.0}
SEARCH = {"voltage_kp": {"low": 0.0, "high": 0.5}, "voltage_ki": {"low": 1.0, "high": 2000.0, "log": True},
          "current_kp": {"low": 1e-3, "high": 0.3, "log": True}, "current_ki": {"low": 0.1, "high": 1000.0,
                                                                                "log": True}}
OPTIONS = {"episodes": 2, "episode_steps": 200}


def definition_file(tmp_path: Path, objective, **extra) -> Path:
    data = {"benchmark": "grid", "method": "pi", "trials": 1, "workers": 1, "search": SEARCH,
            "objective": objective, "lease": {"heartbeat_s": 1, "grace_s": 5}, **extra}
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_in_process(tmp_path: Path, path: Path, enqueued: list[dict], name: str = "s"):
    """Create study `name` of definition `path`, enqueue `enqueued` and run them in this process."""
    definition = study_definition.load_definition(path)
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    opened = storage.open_storage(url, create=True, **definition.lease.storage_options())
    study = storage.create_study(opened, name, definition.directions)
    store_definition(study, definition, str(path), {})
    for params in enqueued:
        study.enqueue_trial(params)
    study, definition = study_store.open_study(url, name)
    workers.run_trials(pool.Worker(0), study, definition.problem.objective(definition), budget=len(enqueued),
                       policy=definition.lease, trial_seed=definition.trial_seed, signals=pool.StopSignals())
    return study, definition, url


def direct_pi(gains: dict, seed: int):
    """The PI on the HPO test case with its episodes re-seeded by `seed`, computed here."""
    test_case = get_benchmark("grid").test_case("hpo", **OPTIONS)
    return objectives.reseeded(test_case, seed).run(GridCascadePI(GridPIGains(**gains)))


@pytest.mark.parametrize("aggregate, extra", [
    ("mean", {}), ("median", {}), ("iqm", {}), ("quantile", {"quantile": 0.25}),
    ("median_failures", {"failure": {"threshold": None}}), ("failure_rate", {"failure": {"threshold": None}}),
])
@pytest.mark.slow
def test_a_3_seed_trial_stores_its_seeds_and_aggregates_them(tmp_path, aggregate, extra):
    seeds = [1000, 1001, 1002]
    direct = [direct_pi(PAPER, seed) for seed in seeds]
    rms = [r.rms_error for r in direct]
    if "failure" in extra:
        # the middle seed's error as the threshold: the worst of the three seeds fails
        extra = {"failure": {"threshold": float(np.median(rms))}}
    objective = {"test_case": "hpo", "options": OPTIONS, "seeds_per_trial": 3, "seed_pool": "1000-1999",
                 "metric": "rms_error", "aggregate": aggregate, **extra}
    study, definition, _ = run_in_process(tmp_path, definition_file(tmp_path, objective), [PAPER])
    trial = study.get_trials()[0]
    assert trial.state == TrialState.COMPLETE
    assert trial.user_attrs["seeds"] == seeds            # pi: the pool's first seeds, the same for every trial
    assert trial.user_attrs["seed_rms_error"] == pytest.approx(rms, rel=1e-12)
    assert trial.user_attrs["seed_mean_reward"] == pytest.approx([r.mean_reward for r in direct], rel=1e-12)
    assert trial.user_attrs["seed_mean_reward_noise_free"] == \
        pytest.approx([r.mean_reward_noise_free for r in direct], rel=1e-12)
    assert len(set(rms)) == 3                            # the seeds really differ
    failed = [e > float(np.median(rms)) for e in rms]
    expected = {"mean": np.mean(rms), "median": np.median(rms), "iqm": scipy.stats.trim_mean(rms, 0.25),
                # rms_error is minimised: the pessimistic quartile is the upper one
                "quantile": np.quantile(rms, 0.75), "median_failures": math.inf, "failure_rate": 1 / 3}[aggregate]
    if aggregate == "median_failures":
        # the failed seed counts as +inf: the median of (best, middle, inf) is the middle seed
        expected = sorted(rms)[1]
    assert trial.value == pytest.approx(expected, rel=1e-12)
    if "failure" in extra:
        assert trial.user_attrs["seed_failed"] == failed and trial.user_attrs["failure_rate"] == pytest.approx(1 / 3)
    assert definition.directions == ("minimize",)
    # budget: every test-case step counted
    assert trial.user_attrs["eval_steps"] == 3 * OPTIONS["episodes"] * OPTIONS["episode_steps"]
    assert trial.user_attrs["train_steps"] == 0 and trial.user_attrs["cpu_s"] > 0


def test_aggregates_against_hand_computed_values():
    values = [-8.0, -1.0, -7.0, -2.0, -6.0, -3.0, -5.0, -4.0]        # a reward: maximised
    spec = lambda how, **kw: ObjectiveSpec(metric="mean_reward", aggregate=how, **kw)  # noqa: E731
    assert objectives.aggregate(values, None, spec("iqm")) == pytest.approx(-4.5)      # mean of -6..-3
    assert objectives.aggregate(values, None, spec("median")) == pytest.approx(-4.5)
    # a quarter of the seeds below: numpy's linear quantile between -7 and -6
    assert objectives.aggregate(values, None, spec("quantile", quantile=0.25)) == pytest.approx(-6.25)
    failed = [v < -5.5 for v in values]                     # 3 of 8 fail
    assert objectives.aggregate(values, failed, spec("failure_rate")) == pytest.approx(3 / 8)
    assert objectives.aggregate(values, failed, spec("median_failures")) == pytest.approx(-4.5)  # the worst failed
    # failures judged per seed (e.g. against the baseline on that seed's run) can hit good values:
    # -1 and -2 count as -inf, so the sorted list is -inf, -inf, -8, -7, -6, -5, -4, -3: (-7 + -6) / 2
    failed = [False, True, False, True, False, False, False, False]
    assert objectives.aggregate(values, failed, spec("median_failures")) == pytest.approx(-6.5)
    assert objectives.aggregate(values, [True] * 4 + [False] * 4, spec("median_failures")) == -math.inf


def test_reseeded_test_cases_differ_per_seed_and_repeat_per_seed():
    test_case = get_benchmark("grid").test_case("hpo", **OPTIONS)
    a, b, again = (objectives.reseeded(test_case, s).episode_seeds for s in (1, 2, 1))
    assert a == again and len(a) == len(test_case.episode_seeds)
    assert not set(a) & set(b) and not set(a) & set(test_case.episode_seeds)


@pytest.mark.slow
def test_wilcoxon_stops_a_clearly_worse_configuration_before_its_last_seed(tmp_path):
    objective = {"test_case": "hpo", "options": {"episodes": 1, "episode_steps": 200}, "seeds_per_trial": 8,
                 "seed_pool": "0-99", "metric": "mean_reward_noise_free", "aggregate": "median"}
    path = definition_file(tmp_path, objective, pruner={"name": "wilcoxon", "p_threshold": 0.1, "n_startup_steps": 2})
    study, _, url = run_in_process(tmp_path, path, [PAPER, DETUNED, PAPER])
    best, worse, same = study.get_trials()
    assert best.state == TrialState.COMPLETE and len(best.user_attrs["seed_mean_reward"]) == 8
    # every seed worse: the one-sided signed-rank p-value after k seeds is 2^-k, below 0.1 from k = 4
    assert worse.state == TrialState.PRUNED
    stored = worse.user_attrs["seed_mean_reward_noise_free"]
    assert len(stored) == 4 and all(w < b for w, b in zip(stored, best.user_attrs["seed_mean_reward_noise_free"]))
    assert sorted(worse.intermediate_values) == [0, 1, 2, 3]
    assert worse.user_attrs["eval_steps"] == 4 * 200          # the pruned trial's spend counts
    assert same.state == TrialState.COMPLETE                  # an equal configuration is not pruned
    status = study_results.status("s", storage_url=url)
    assert status.spent["eval_steps"] == (8 + 4 + 8) * 200
    assert "over 8 seeds" in status.text() and "spent:" in status.text()


def pareto(values: dict[int, tuple[float, float]], directions) -> set[int]:
    """The non-dominated trials, by definition (an independent reference for optuna's best_trials)."""
    sign = [1 if d == "maximize" else -1 for d in directions]
    better = lambda a, b: all(s * x >= s * y for s, x, y in zip(sign, a, b)) and a != b  # noqa: E731
    return {n for n, v in values.items() if not any(better(w, v) for m, w in values.items() if m != n)}


@pytest.mark.slow
@pytest.mark.parametrize("select", [{"objective": 1}, {"weights": [1.0, 100.0]}])
def test_multi_objective_best_writes_the_configuration_its_rule_selects(tmp_path, capsys, select):
    objective = [{"test_case": "hpo", "options": OPTIONS, "seeds_per_trial": 2, "seed_pool": "0-99",
                  "metric": "rms_error", "aggregate": "median"},
                 {"metric": "mean_reward", "aggregate": "mean"}]
    configs = [PAPER, DETUNED, {**PAPER, "current_kp": 0.1}, {**PAPER, "voltage_kp": 0.3, "voltage_ki": 50.0}]
    study, definition, url = run_in_process(tmp_path, definition_file(tmp_path, objective, select=select), configs)
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 4 and definition.directions == ("minimize", "maximize")
    values = {t.number: tuple(t.values) for t in trials}
    front = pareto(values, definition.directions)
    assert {t.number for t in study.best_trials} == front
    if "objective" in select:
        chosen = max(front, key=lambda n: values[n][1])
    else:
        chosen = max(front, key=lambda n: -1.0 * values[n][0] + 100.0 * values[n][1])
    out = tmp_path / "best.yaml"
    assert main(["study", "best", "s", "--out", str(out), "--storage", url]) == 0
    assert yaml.safe_load(out.read_text())["config"] == pytest.approx(trials[chosen].params)
    frame = study_results.export("s", fmt="csv", out=tmp_path / "t.csv", storage_url=url)
    frame = pd.read_csv(frame)
    assert set(frame.loc[frame["pareto"], "number"]) == front
    assert [json.loads(v) for v in frame["seed_values"]] == [t.user_attrs["seed_rms_error"] for t in trials]
    assert (frame["cumulative_env_steps"].diff().fillna(frame["env_steps"]) == frame["env_steps"]).all()
    capsys.readouterr()
    assert main(["study", "status", "s", "--storage", url]) == 0
    text = capsys.readouterr().out
    assert f"Pareto front ({len(front)} trials)" in text and f"best: trial {chosen}," in text


def test_the_seed_pool_is_recorded_for_sweeps(tmp_path):
    objective = {"test_case": "hpo", "options": OPTIONS, "seed_pool": "40-49"}
    study, _, _ = run_in_process(tmp_path, definition_file(tmp_path, objective), [PAPER])
    assert study.user_attrs[SEED_POOL_ATTR] == {"low": 40, "high": 49}
    default = study_definition.load_definition(definition_file(tmp_path, {"options": OPTIONS}, seed=7))
    assert default.objective.seed_pool.text() == "1007000-1007999"
    # agent trials draw distinct seeds from the pool with their own seed, reproducibly
    agent = study_definition.parse_definition({"benchmark": "grid", "method": "ddpg", "budget_steps": 100,
                                      "objective": {"seeds_per_trial": 3, "seed_pool": "0-9"}})
    draws = [agent.seeds_of(s) for s in (0, 1, 0)]
    assert draws[0] == draws[2] and draws[0] != draws[1]
    assert all(len(set(d)) == 3 and set(d) <= set(range(10)) for d in draws)


@pytest.mark.parametrize("objective, extra, message", [
    ({"seeds_per_trial": 1}, {"pruner": {"name": "wilcoxon"}}, "needs objective.seeds_per_trial >= 2"),
    ({"seeds_per_trial": 3}, {"pruner": {"name": "median"}}, "method pi trains nothing"),
    ({"seeds_per_trial": 3}, {"pruner": {"name": "median", "axis": "seeds"}}, "pruner median prunes on training_steps"),
    ({"seeds_per_trial": 3}, {"pruner": {"name": "wilcoxon", "p_threshold": 1.5}},
     "p_threshold = 1.5 must be in (0, 1)"),
    ({"aggregate": "failure_rate"}, {}, "needs objective.failure"),
    ({"failure": {"threshold": 1, "baseline_factor": 2}}, {}, "exactly one of baseline_factor"),
    ({"seed_pool": "9-3"}, {}, "seed_pool = '9-3'"),
    ({"seeds_per_trial": 5, "seed_pool": "0-3"}, {}, "exceeds the 4 seeds"),
    ({"metric": "rms"}, {}, "objective.metric = 'rms' is not allowed"),
    ({"aggregate": "mean", "quantile": 0.1}, {}, "only used by aggregate quantile"),
    ([{"metric": "rms_error"}, {"metric": "mean_reward"}], {}, "select: a multi-objective study needs"),
    ([{"metric": "rms_error"}, {"test_case": "validation"}], {"select": {"objective": 0}},
     "objective[1].test_case: every objective scores the same runs"),
    ([{"metric": "rms_error"}, {"metric": "mean_reward"}], {"select": {"objective": 2}}, "select.objective = 2"),
    ([{"seeds_per_trial": 3}, {"metric": "rms_error"}], {"select": {"objective": 0}, "pruner": {"name": "wilcoxon"}},
     "a multi-objective study cannot prune"),
])
def test_bad_robust_settings_are_one_line_exit_2(tmp_path, capsys, objective, extra, message):
    path = definition_file(tmp_path, objective, **extra)
    before = sorted(os.listdir(tmp_path))
    assert main(["study", "launch", str(path), "--storage", f"sqlite:///{tmp_path / 's.db'}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(os.listdir(tmp_path)) == before


def test_the_definition_round_trips_with_every_new_setting(tmp_path):
    objective = [{"test_case": "hpo", "options": OPTIONS, "seeds_per_trial": 3, "seed_pool": "0-99",
                  "metric": "rms_error", "aggregate": "quantile", "quantile": 0.1,
                  "failure": {"baseline_factor": 2.0}},
                 {"metric": "rms_error", "aggregate": "failure_rate"}]
    definition = study_definition.load_definition(definition_file(tmp_path, objective, select={"weights": [1, 0.5]}))
    assert study_definition.parse_definition(definition.to_dict()) == definition
    assert definition.directions == ("minimize", "minimize")


@pytest.mark.slow
def test_an_agent_trial_with_seed_pruning_trains_and_scores_each_seed(tmp_path):
    tiny = {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16, "batch_size": 16,
            "train_freq": 50, "episode_steps": 150, "learning_starts": 50}
    data = {"benchmark": "grid", "method": "sec-ddpg", "budget_steps": 300, "evaluations": 2, "trials": 1,
            "search": ["learning_rate", "gamma"], "fixed": {**tiny, **LR_FLOOR}, "pruner": {"name": "wilcoxon"},
            "objective": {"options": {"episodes": 1, "episode_steps": 100}, "seeds_per_trial": 2,
                          "seed_pool": "0-9", "metric": "rms_error", "aggregate": "median"},
            "lease": {"heartbeat_s": 1, "grace_s": 5}}
    path = tmp_path / "agent.yaml"
    path.write_text(yaml.safe_dump(data))
    study, definition, _ = run_in_process(tmp_path, path, [{"learning_rate": 1e-3, "gamma": 0.9}])
    trial = study.get_trials()[0]
    assert trial.state == TrialState.COMPLETE and len(trial.user_attrs["seeds"]) == 2
    assert trial.value == pytest.approx(float(np.median(trial.user_attrs["seed_rms_error"])))
    # a seed-axis pruner sees one value per seed (at its index), no learning curve
    assert trial.intermediate_values == dict(enumerate(trial.user_attrs["seed_rms_error"]))
    assert trial.user_attrs["train_steps"] == 600 and trial.user_attrs["eval_steps"] == 200
