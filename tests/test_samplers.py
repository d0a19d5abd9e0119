"""The study sampler draws each trial's parameters from the study's seed and the trial's draw
number: a study interrupted and resumed (its killed trial re-queued) samples what an
uninterrupted one samples, and another worker or process changes nothing."""
import optuna
import pytest
from optuna.trial import TrialState

from hpo.execution import lease, storage
from hpo.studies.samplers import make_sampler
from hpo.studies.specs import SamplerSpec

from helpers import url_of


def objective(trial: optuna.Trial) -> float:
    x = trial.suggest_float("x", -5.0, 5.0)
    y = trial.suggest_int("y", 0, 20)
    return -(x - 1.0) ** 2 - abs(y - 7)


def study_at(tmp_path, name: str, spec: SamplerSpec) -> optuna.Study:
    opened = storage.open_storage(url_of(tmp_path), create=True)
    storage.create_study(opened, name)
    return storage.load_study(opened, name, sampler=make_sampler(spec, seed=11))


def completed_params(study: optuna.Study) -> list[dict]:
    return [t.params for t in study.get_trials() if t.state == TrialState.COMPLETE]


@pytest.mark.parametrize("spec", [SamplerSpec("random"), SamplerSpec("tpe", startup_trials=2)])
def test_a_killed_and_resumed_study_samples_what_an_uninterrupted_one_does(tmp_path, spec):
    uninterrupted = study_at(tmp_path, "a", spec)
    uninterrupted.optimize(objective, n_trials=6)

    resumed = study_at(tmp_path, "b", spec)
    resumed.optimize(objective, n_trials=2)
    killed = resumed.ask()
    objective(killed)                      # sampled, then its process dies before it is told
    frozen = storage.frozen_trial(resumed, killed)
    storage.fail_trial(resumed, killed, {"fail_reason": "killed"})
    lease.requeue(resumed, storage.frozen_trial(resumed, killed), policy=lease.LeasePolicy(), reason="killed")
    # a new process: a new sampler object, the retry first, then fresh draws
    again = storage.load_study(storage.open_storage(url_of(tmp_path)), "b", sampler=make_sampler(spec, seed=11))
    again.optimize(objective, n_trials=4)
    assert frozen.params == completed_params(again)[2]
    assert completed_params(again) == completed_params(uninterrupted)


def test_the_seed_changes_the_draws(tmp_path):
    first, second = study_at(tmp_path, "a", SamplerSpec("random")), study_at(tmp_path, "b", SamplerSpec("random"))
    second.sampler = make_sampler(SamplerSpec("random"), seed=12)
    first.optimize(objective, n_trials=3)
    second.optimize(objective, n_trials=3)
    assert completed_params(first) != completed_params(second)
