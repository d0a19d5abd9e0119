"""Studies on a real PostgreSQL server (the session's throwaway cluster, tests/postgres_server.py)
and on optuna's journal file: two workers, a worker killed with kill -9 then resume; and `storage
copy` from SQLite to PostgreSQL and back.
"""
import os
import signal
import subprocess
import sys

import optuna
import pytest
from optuna.distributions import FloatDistribution, IntDistribution
from optuna.trial import TrialState

from envs.errors import InputError
from hpo.cli.main import main
from hpo.execution import lease, storage
from hpo.studies import engine as study_engine
from hpo.studies import results as study_results

from helpers import REPO, assert_same_trials, freeze_a_running_trial, pi_study, running_trials


def trials_of(url: str, name: str) -> list[optuna.trial.FrozenTrial]:
    return storage.load_study(storage.open_storage(url), name).get_trials()


@pytest.fixture(params=[pytest.param("postgres", marks=pytest.mark.postgres), "journal"])
def study_url(request, tmp_path):
    if request.param == "postgres":
        return request.getfixturevalue("postgres_url")
    return f"journal:///{tmp_path / 'studies.log'}"


@pytest.mark.slow
def test_two_workers_share_one_storage(tmp_path, study_url):
    # trials long enough that the later of the two workers starts before the first has run them all
    path = pi_study(tmp_path / "pi.yaml", trials=6, episodes=2, episode_steps=4000)
    result = study_engine.launch(path, name="pi", storage_url=study_url)
    everything = trials_of(study_url, "pi")
    assert not [t for t in everything if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    trials = [t for t in everything if t.state == TrialState.COMPLETE]
    assert len(trials) == 6
    assert len({tuple(sorted(t.params.items())) for t in trials}) == len(trials)
    assert {t.user_attrs["worker"] for t in trials} == {0, 1}
    assert [t.user_attrs["seed"] for t in trials] == [t.number for t in trials]
    assert result.finished == len(trials) and result.best_value == max(t.value for t in trials)
    assert study_results.status("pi", storage_url=study_url).finished == len(trials)


@pytest.mark.slow
def test_kill_9_a_worker_then_resume(tmp_path, study_url):
    path = pi_study(tmp_path / "pi.yaml", trials=6, episodes=10, episode_steps=1000)
    launcher = subprocess.Popen([sys.executable, "-m", "hpo.cli", "study", "launch", str(path), "--name", "pi",
                                 "--storage", study_url], cwd=tmp_path, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    victim = freeze_a_running_trial(lambda: running_trials(study_url, "pi"), launcher)
    before = {t.number: (t.params, t.value) for t in trials_of(study_url, "pi") if t.state == TrialState.COMPLETE}
    os.kill(victim.user_attrs["pid"], signal.SIGKILL)
    launcher.communicate(timeout=120)

    study_engine.resume("pi", storage_url=study_url)
    trials = trials_of(study_url, "pi")
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert trials[victim.number].state == TrialState.FAIL
    assert "is gone" in trials[victim.number].user_attrs["fail_reason"]
    retries = [t for t in trials if lease.retried_from(t) == victim.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    assert retries[0].params == victim.params
    assert retries[0].user_attrs["seed"] == victim.user_attrs["seed"]
    for number, (params, value) in before.items():
        assert (trials[number].params, trials[number].value) == (params, value)
    assert sum(t.state == TrialState.COMPLETE for t in trials) == 6


def make_varied_study(url: str, name: str) -> optuna.Study:
    """A study with a trial in every state, intermediate values, a retry and attrs of every JSON kind."""
    study = storage.create_study(storage.open_storage(url, create=True), name)
    study.set_user_attr("definition", {"method": "pi", "search": {"x": {"low": 0.0, "high": 1.0}}})
    study.set_user_attr("launches", 2)
    study._storage.set_study_system_attr(study._study_id, "sweep_cells", [[0, 1], [1, 2]])
    distributions = {"x": FloatDistribution(1e-3, 1.0, log=True), "n": IntDistribution(1, 8)}
    for number in range(3):
        trial = study.ask(distributions)
        trial.set_user_attr("seed", number)
        trial.set_user_attr("worker", number % 2)
        for step in (100, 200):
            trial.report(-1.0 / (number + step), step)
        study.tell(trial, -float(number) - trial.params["x"])
    study.tell(study.ask(distributions), state=TrialState.PRUNED)
    study.ask(distributions)     # left RUNNING: a copy taken while a study runs
    failed = study.ask(distributions)
    failed.set_user_attr("seed", 4)
    failed.set_user_attr("fail_reason", "worker 1 (pid 4242 on node7) is gone")
    frozen = study.tell(failed, state=TrialState.FAIL)
    lease.requeue(study, frozen, policy=lease.LeasePolicy(), reason="worker 1 (pid 4242 on node7) is gone")
    return study


@pytest.mark.postgres
def test_storage_copy_sqlite_to_postgres_and_back_and_to_a_journal(tmp_path, postgres_url, capsys):
    sqlite_url = f"sqlite:///{tmp_path / 'laptop.db'}"
    original = make_varied_study(sqlite_url, "varied")
    make_varied_study(sqlite_url, "other")
    assert {t.state for t in original.trials} == set(TrialState)

    assert main(["storage", "copy", sqlite_url, postgres_url]) == 0
    assert capsys.readouterr().out.splitlines() == ["copied study varied (7 trials)", "copied study other (7 trials)"]
    back_url = f"sqlite:///{tmp_path / 'back.db'}"
    assert main(["storage", "copy", postgres_url, back_url, "--study", "varied"]) == 0
    assert optuna.get_all_study_names(back_url) == ["varied"]
    journal_url = f"journal:///{tmp_path / 'varied.log'}"
    assert main(["storage", "copy", back_url, journal_url]) == 0
    for url in (postgres_url, back_url, journal_url):
        copy = storage.load_study(storage.open_storage(url), "varied")
        assert copy.direction == original.direction and copy.user_attrs == original.user_attrs
        assert copy._storage.get_study_system_attrs(copy._study_id) == \
            original._storage.get_study_system_attrs(original._study_id)
        assert_same_trials(copy.trials, original.trials)
    # the retry still points at the trial it retries
    assert lease.retried_from(trials_of(back_url, "varied")[6]) == 5

    # a destination that has the study already: refused, one line, nothing copied
    capsys.readouterr()
    assert main(["storage", "copy", sqlite_url, back_url]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "study 'varied' already exists" in err
    assert optuna.get_all_study_names(back_url) == ["varied"]
    with pytest.raises(InputError, match="no study named 'nope'"):
        storage.copy_studies(sqlite_url, f"sqlite:///{tmp_path / 'new.db'}", ["nope"])
    assert not (tmp_path / "new.db").exists()


def test_postgres_url_without_its_driver_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "psycopg", None)      # what `import psycopg` sees without the package
    with pytest.raises(InputError, match=r"needs the Python driver psycopg, .*\(pip install psycopg\[binary\]\)"):
        storage.resolve_url("postgresql://user@db.example.org/studies")
