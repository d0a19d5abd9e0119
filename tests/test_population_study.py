"""Studies on the population engine (`engine: population`): a worker trains several trials (every
seed of each) as one population and tells each trial its own result. Since a member is the agent
it is alone, bit for bit, a trial's stored values do not depend on how many trials shared its
population; the budget is exact; the sb3 engine agrees within float32 round-off at a short budget.
Tiny networks and budgets."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from optuna.trial import TrialState

from hpo.cli.main import main
from hpo.execution import storage
from hpo.studies import definition as study_definition
from hpo.studies import engine as study_engine
from reports.tuning import study_budget

from helpers import LR_FLOOR, TINY_SWEEP_CONFIG, url_of

pytestmark = pytest.mark.slow

# trials of different configurations: learning rates, discounts, widths, minibatch sizes, train_freq
PARAMS = [{"learning_rate": 1e-3, "gamma": 0.9, "critic_neurons": 16, "batch_size": 16, "train_freq": 50},
          {"learning_rate": 3e-4, "gamma": 0.95, "critic_neurons": 40, "batch_size": 32, "train_freq": 25},
          {"learning_rate": 2e-3, "gamma": 0.8, "critic_neurons": 24, "batch_size": 48, "train_freq": 50},
          {"learning_rate": 5e-4, "gamma": 0.99, "critic_neurons": 16, "batch_size": 16, "train_freq": 10},
          {"learning_rate": 1e-4, "gamma": 0.9, "critic_neurons": 33, "batch_size": 24, "train_freq": 20}]
FIXED = {k: v for k, v in {**TINY_SWEEP_CONFIG, **LR_FLOOR}.items() if k not in PARAMS[0]}


def study_file(tmp_path, engine: str, population: int | None = None, trials: int = len(PARAMS)):
    data = {"benchmark": "grid", "method": "sec-ddpg", "engine": engine, "budget_steps": 300, "trials": trials,
            "workers": 1, "search": sorted(PARAMS[0]), "fixed": FIXED,
            "objective": {"options": {"episodes": 2, "episode_steps": 100}, "seeds_per_trial": 2,
                          "seed_pool": "0-9"},
            "lease": {"heartbeat_s": 1, "grace_s": 5}}
    if population is not None:
        data["population"] = population
    path = tmp_path / f"{engine}{population or ''}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_enqueued(tmp_path, name: str, path, params=PARAMS) -> list:
    """Study `name` of `path` with `params` enqueued (so every engine trains the same trials), run
    by one worker in this process; its trials in number order."""
    url = url_of(tmp_path)
    study_engine.launch(path, name=name, storage_url=url, create_only=True)
    study = storage.load_study(storage.open_storage(url), name)
    for values in params:
        study.enqueue_trial(values)
    study_engine.serve(url, name)
    return sorted(storage.load_study(storage.open_storage(url), name).trials, key=lambda t: t.number)


def stored(trials) -> list:
    return [(t.state, t.params, t.values, t.user_attrs["seeds"], t.user_attrs["seed_mean_reward"],
             t.user_attrs["seed_rms_error"]) for t in trials]


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("alone")
    return run_enqueued(tmp_path, "alone", study_file(tmp_path, "population", 1))


def test_a_trial_stores_the_same_values_whatever_population_it_trained_in(tmp_path, one_at_a_time):
    together = run_enqueued(tmp_path, "together", study_file(tmp_path, "population", 4))
    assert [t.state for t in together] == [TrialState.COMPLETE] * len(PARAMS)
    assert stored(together) == stored(one_at_a_time)          # equal floats, every seed's metrics
    # two populations: trials 0-3, then trial 4 (the budget is exact: none beyond it, none lost)
    assert [t.user_attrs.get("batch") for t in together] == [[0, 1, 2, 3]] * 4 + [None]
    assert all("batch" not in t.user_attrs for t in one_at_a_time)
    assert len({t.user_attrs["seed"] for t in together}) == len(PARAMS)
    # the report's budget counts a population's CPU time once, shared by its trials
    seconds = [t.user_attrs["cpu_s"] for t in together]
    assert max(seconds[:4]) < 1.1 * min(seconds[:4])     # each the whole population's (told one after another)
    definition = study_definition.load_definition(study_file(tmp_path, "population", 4))
    budget = study_budget(storage.load_study(storage.open_storage(url_of(tmp_path)), "together"), definition)
    assert budget["cpu_hours"] * 3600 == pytest.approx(sum(seconds[:4]) / 4 + seconds[4])
    assert budget["env_steps"] == 300 * 2 * len(PARAMS)


def test_the_sb3_engine_agrees_within_round_off(tmp_path, one_at_a_time):
    sb3 = run_enqueued(tmp_path, "sb3", study_file(tmp_path, "sb3"))
    assert [t.params for t in sb3] == [t.params for t in one_at_a_time]
    assert [t.user_attrs["seeds"] for t in sb3] == [t.user_attrs["seeds"] for t in one_at_a_time]
    for a, b in zip(sb3, one_at_a_time):
        np.testing.assert_allclose(a.user_attrs["seed_mean_reward"], b.user_attrs["seed_mean_reward"], rtol=1e-4)


def test_new_trials_are_drawn_for_a_population_and_the_budget_holds(tmp_path):
    """3 enqueued trials and 4 drawn by the sampler (7 in all), populations of 3."""
    trials = run_enqueued(tmp_path, "drawn", study_file(tmp_path, "population", 3, trials=7), params=PARAMS[:3])
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 7
    assert all(math.isfinite(t.value) for t in trials)
    assert [t.user_attrs.get("batch") for t in trials] == [[0, 1, 2]] * 3 + [[3, 4, 5]] * 3 + [None]
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 7


@pytest.mark.parametrize("extra, message", [
    ({"engine": "population", "evaluations": 2}, "evaluations = 2: engine population trains to the end"),
    ({"engine": "batched", "population": 4}, "population: a setting of engine population"),
    ({"engine": "population", "population": 0}, "population"),
    ({"engine": "population", "pruner": {"name": "wilcoxon"}, "objective": {"seeds_per_trial": 3}},
     "engine population trains a trial's seeds at once"),
])
def test_bad_population_settings_are_refused(tmp_path, capsys, extra, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"benchmark": "grid", "method": "sec-ddpg", "budget_steps": 300,
                                    "search": ["gamma"], **extra}))
    assert main(["study", "launch", str(path), "--storage", url_of(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
