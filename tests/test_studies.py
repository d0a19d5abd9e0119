"""HPO studies on SQLite: parallel workers, kills and resume, fingerprints, bad input, export/best.

The PI study (no training) exercises the engine; its objective is cut to a few short episodes in
the definition files written here. One agent study checks the training objective end to end.
"""
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import optuna
import pandas as pd
import pytest
import yaml
from optuna.trial import TrialState

from envs.errors import InputError
from hpo.agents import runfile, schema, search
from hpo.cli.main import main
from hpo.execution import lease, pool, sqlite, storage, workers
from hpo.studies import definition as study_definition
from hpo.studies import engine as study_engine
from hpo.studies import fingerprint as study_fingerprint
from hpo.studies import problem as study_problem
from hpo.studies import results as study_results
from hpo.studies import store as study_store

from helpers import PI_SEARCH, REPO, freeze_a_running_trial, pi_study, running_trials, url_of


def load(tmp_path: Path, name: str) -> optuna.Study:
    # what optuna-dashboard does: a plain optuna storage on the same file
    return optuna.load_study(study_name=name, storage=url_of(tmp_path))


def start_launch(tmp_path: Path, path: Path, *flags: str) -> subprocess.Popen:
    """`sec-hpo study launch` in its own process group (the tests signal it and its workers)."""
    return subprocess.Popen([sys.executable, "-m", "hpo.cli", "study", "launch", str(path), "--name", "pi",
                             "--storage", url_of(tmp_path), *flags], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                            start_new_session=True)


@pytest.mark.slow
def test_two_workers_share_one_sqlite_file(tmp_path, capfd):
    path = pi_study(tmp_path / "pi.yaml", trials=8)
    result = study_engine.launch(path, name="pi", storage_url=url_of(tmp_path), enqueue_paper=True)
    output = capfd.readouterr()
    assert "locked" not in output.out + output.err
    study = load(tmp_path, "pi")
    trials = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(trials) == 8
    assert len({tuple(sorted(t.params.items())) for t in trials}) == len(trials)
    assert {t.user_attrs["worker"] for t in trials} <= {0, 1}     # a late-starting worker may find none left
    (paper,) = [t for t in trials if t.user_attrs.get("source") == "paper"]
    assert paper.params == {"voltage_kp": 0.0, "voltage_ki": 182.0, "current_kp": 0.0308, "current_ki": 13.3584}
    assert [t.user_attrs["seed"] for t in trials] == [t.number for t in trials]
    assert result.finished == len(trials) and result.best_value == max(t.value for t in trials)
    with sqlite3.connect(tmp_path / "studies.db") as connection:
        assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    # the stored definition and provenance
    assert study.user_attrs["fingerprint"] == study_fingerprint.fingerprint(study_definition.load_definition(path))
    assert {"versions", "git_revision"} <= set(study.user_attrs["provenance"])

    # status, export and best read the same study
    assert main(["study", "status", "pi", "--storage", url_of(tmp_path)]) == 0
    assert f"{len(trials)}/8 finished" in capfd.readouterr().out
    for fmt in ("csv", "parquet"):
        out = study_results.export("pi", fmt=fmt, out=tmp_path / f"t.{fmt}", storage_url=url_of(tmp_path))
        frame = pd.read_csv(out) if fmt == "csv" else pd.read_parquet(out)
        # one row per trial: a worker racing for the last slot may add a given-back FAIL trial
        assert len(frame) == len(study.get_trials())
        assert (frame["state"] == "COMPLETE").sum() == len(trials)
        assert {"state", "value", "duration_s", "attr_seed", "attr_worker", "attr_objective_s",
                "params_voltage_ki"} <= set(frame.columns)
    best = yaml.safe_load(study_results.best("pi", out=tmp_path / "best.yaml",
                                             storage_url=url_of(tmp_path)).read_text())
    assert best["method"] == "pi" and set(best["config"]) == set(PI_SEARCH)


@pytest.mark.slow
def test_kill_9_a_worker_then_resume(tmp_path):
    path = pi_study(tmp_path / "pi.yaml", trials=6, episodes=10, episode_steps=1000)
    launcher = start_launch(tmp_path, path)
    victim = freeze_a_running_trial(lambda: running_trials(url_of(tmp_path), "pi"), launcher)
    before = {t.number: (t.params, t.value) for t in load(tmp_path, "pi").get_trials(states=(TrialState.COMPLETE,))}
    os.kill(victim.user_attrs["pid"], signal.SIGKILL)
    launcher.communicate(timeout=120)

    study_engine.resume("pi", storage_url=url_of(tmp_path))
    trials = load(tmp_path, "pi").get_trials()
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert trials[victim.number].state == TrialState.FAIL
    assert "is gone" in trials[victim.number].user_attrs["fail_reason"]
    retries = [t for t in trials if lease.retried_from(t) == victim.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    # optuna's own reading of its retry attributes works on our retries
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        assert optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(retries[0]) == victim.number
    assert retries[0].params == victim.params
    assert retries[0].user_attrs["seed"] == victim.user_attrs["seed"]
    for number, (params, value) in before.items():
        assert (trials[number].params, trials[number].value) == (params, value)
    assert sum(t.state == TrialState.COMPLETE for t in trials) == 6


@pytest.mark.slow
def test_resume_keeps_the_budget_and_workers_given_at_launch(tmp_path, capsys):
    # the file says 4 trials and 1 worker; the launch says 6 and 2, then its process group is killed
    path = pi_study(tmp_path / "pi.yaml", trials=4, workers=1, episodes=4, episode_steps=500)
    launcher = start_launch(tmp_path, path, "--trials", "6", "--workers", "2")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
            load_if_exists(tmp_path, "pi") and len(load(tmp_path, "pi").get_trials(states=(TrialState.COMPLETE,
                                                                                           ))) >= 1):
        time.sleep(0.1)
    os.killpg(launcher.pid, signal.SIGKILL)
    launcher.communicate(timeout=30)
    assert main(["study", "status", "pi", "--storage", url_of(tmp_path)]) == 0
    assert "/6 finished" in capsys.readouterr().out
    # a worker killed between taking a trial and recording itself leaves a trial stale only after
    # lease.grace_s: resume waits for it (test_a_trial_taken_by_a_worker_killed_before_recording_itself_is_waited_for)
    result = study_engine.resume("pi", storage_url=url_of(tmp_path))
    assert result.budget == 6 and result.finished == 6
    assert study_store.open_study(url_of(tmp_path), "pi")[1].workers == 2
    # a budget given on the command line later wins, and stays
    assert study_engine.resume("pi", storage_url=url_of(tmp_path), trials=7).finished == 7
    assert study_results.status("pi", storage_url=url_of(tmp_path)).budget == 7


def load_if_exists(tmp_path: Path, name: str) -> bool:
    return bool(running_trials(url_of(tmp_path), name)) or (tmp_path / "studies.db").exists() and \
        storage.study_exists(url_of(tmp_path), name)


def test_a_new_trial_beyond_the_budget_is_given_back_unrun(tmp_path, monkeypatch):
    # the race of fast trials: another worker takes the last slot between this worker's budget
    # check and its ask (wants_work said yes on stale counts); the asked trial must not run
    policy = lease.LeasePolicy(heartbeat_s=1, grace_s=5)
    study = storage.create_study(storage.open_storage(url_of(tmp_path), create=True, **policy.storage_options()), "s")
    ran = []

    def objective(trial):
        ran.append(trial.number)
        return trial.suggest_float("x", 0, 1)

    run = dict(budget=2, policy=policy, trial_seed=lambda n: n, signals=pool.StopSignals())
    workers.run_trials(pool.Worker(0), study, objective, **run)
    assert ran == [0, 1]
    answers = iter([True])
    real = workers.wants_work
    monkeypatch.setattr(workers, "wants_work",
                        lambda study, budget, **options: next(answers, None) or real(study, budget, **options))
    workers.run_trials(pool.Worker(0), study, objective, **run)
    assert ran == [0, 1]
    extra = study.get_trials()[2]
    assert extra.state == TrialState.FAIL and extra.user_attrs[lease.GIVEN_BACK] and not extra.params
    counts = study_results.state_counts(study.get_trials())
    assert (counts["COMPLETE"], counts["FAIL"], counts["GIVEN_BACK"]) == (2, 0, 1)
    # with one slot left, two new running trials share it in number order, whoever looks first
    budget = 3
    first, second = study.ask(), study.ask()
    assert [workers.over_budget(study, t, budget) for t in (second, first)] == [True, False]


def test_a_trial_taken_by_a_worker_killed_before_recording_itself_is_waited_for(tmp_path):
    # a worker killed between Study.ask and record_holder leaves a RUNNING trial with no holder,
    # stale only after grace_s; a resume must wait that out and run it, not end with it RUNNING
    policy = lease.LeasePolicy(heartbeat_s=1, grace_s=2)
    study = storage.create_study(storage.open_storage(url_of(tmp_path), create=True, **policy.storage_options()), "s")
    for x in (0.1, 0.2, 0.3):
        study.enqueue_trial({"x": x})
    orphan = study.ask()                     # taken, never recorded: its worker "died"
    assert lease.untaken_wait(study, policy) == pytest.approx(2, abs=0.5)
    ran = []

    def objective(trial):
        ran.append(trial.suggest_float("x", 0, 1))
        return ran[-1]

    start = time.monotonic()
    workers.run_trials(pool.Worker(0), study, objective, budget=3, policy=policy, trial_seed=lambda n: n,
                       signals=pool.StopSignals(), queued_only=True)
    assert time.monotonic() - start >= 1.5    # it waited for the grace period
    trials = study.get_trials()
    assert trials[orphan.number].state == TrialState.FAIL
    assert trials[orphan.number].user_attrs["fail_reason"] == "no holder recorded"
    assert sorted(ran) == [0.1, 0.2, 0.3]     # the orphan's retry ran with its parameters
    assert lease.untaken_wait(study, policy) is None
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))


@pytest.mark.slow
def test_sigterm_fails_running_trials_and_requeues_them(tmp_path):
    path = pi_study(tmp_path / "pi.yaml", trials=20, episodes=10, episode_steps=1000)
    launcher = start_launch(tmp_path, path)
    deadline = time.monotonic() + 60
    while not running_trials(url_of(tmp_path), "pi") and time.monotonic() < deadline:
        time.sleep(0.2)
    launcher.send_signal(signal.SIGTERM)
    _, err = launcher.communicate(timeout=60)
    assert launcher.returncode == 143   # 128 + SIGTERM
    assert "study resume pi" in err
    trials = load(tmp_path, "pi").get_trials()
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert failed and all(t.user_attrs["fail_reason"] == "interrupted by SIGTERM" for t in failed)
    waiting = {lease.retried_from(t): t.params for t in trials if t.state == TrialState.WAITING}
    assert waiting == {t.number: t.params for t in failed}


@pytest.mark.slow
def test_resume_refuses_a_changed_search_space(tmp_path, capsys):
    path = pi_study(tmp_path / "pi.yaml", trials=2, workers=1)
    study_engine.launch(path, storage_url=url_of(tmp_path))
    edited = yaml.safe_load(path.read_text())
    edited["search"]["voltage_ki"]["high"] = 500.0
    edited["trials"] = 3                      # the budget may change; it is not part of the fingerprint
    path.write_text(yaml.safe_dump(edited))
    capsys.readouterr()
    assert main(["study", "resume", "pi", "--storage", url_of(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "search space (voltage_ki [1, 2000] log -> [1, 500] log)" in err
    assert len(load(tmp_path, "pi").trials) == 2
    study_engine.resume("pi", storage_url=url_of(tmp_path), force=True)
    expected = study_fingerprint.fingerprint(study_definition.load_definition(path))
    assert load(tmp_path, "pi").user_attrs["fingerprint"] == expected
    assert len(load(tmp_path, "pi").trials) == 3


@pytest.mark.parametrize("text, storage_name, message", [
    ("benchmark: grid\nmethod: pi\nsearch: {voltage_ki: {low: 1, high: 2}\n", "s.db", "not valid YAML"),
    ("benchmark: grid\nmethod: pi\ntrails: 5\nsearch: {voltage_ki: {low: 1, high: 2}}\n", "s.db",
     "unknown field trails"),
    ("benchmark: grid\nmethod: pi\nsearch: {}\n", "s.db", "empty search space"),
    ("benchmark: grid\nmethod: ddpg\nbudget_steps: 100\nsearch: []\n", "s.db", "empty search space"),
    ("benchmark: grid\nmethod: ddpg\nbudget_steps: 100\nsearch: [gamma]\nfixed: {gamma: 0.9}\n", "s.db",
     "gamma is both searched and fixed"),
    ("benchmark: grid\nmethod: sec-ddpg\nbudget_steps: 100\nsearch: [gammma]\n", "s.db",
     "unknown hyperparameter 'gammma'"),
    # half of such a search's trials would be invalid (alpha below the default final rate 3.13e-4)
    ("benchmark: grid\nmethod: ddpg\nbudget_steps: 100\nsearch: [learning_rate]\n", "s.db",
     "search: learning_rate is searched down to 1e-06, but final_learning_rate stays 0.000313 (the default)"),
    ("benchmark: grid\nmethod: ddpg\nbudget_steps: 100\nsearch: [learning_rate]\nfixed: {final_learning_rate: 1e-5}\n",
     "s.db", "final_learning_rate stays 1e-05 (fixed) and must be at most learning_rate"),
    ("benchmark: grid\nmethod: ddpg\nbudget_steps: 100\nsearch: [lr_decay_start]\n", "s.db",
     "search: lr_decay_start is searched up to 1, but lr_decay_end stays 0.324 (the default)"),
    ("benchmark: grid\nmethod: pi\nsearch: {voltage_ki: {low: 1, high: 2}}\nsampler: {name: bayes}\n", "s.db",
     "sampler.name = 'bayes' is not allowed"),
    ("benchmark: grid\nmethod: sec-ddpg\nbudget_steps: 100\npruner: {name: median, reduction_factor: 2}\n", "s.db",
     "pruner.reduction_factor: not an option of pruner median"),
    ("benchmark: grid\nmethod: pi\nsearch: {voltage_ki: {low: 1, high: 2}}\n", "missing/s.db", "does not exist"),
    ("benchmark: grid\nmethod: pi\nsearch: {voltage_ki: {low: 1, high: 2}}\n", "file.txt/s.db", "is not a directory"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, text, storage_name, message):
    (tmp_path / "file.txt").write_text("")
    (tmp_path / "bad.yaml").write_text(text)
    before = sorted(os.listdir(tmp_path))
    argv = ["study", "launch", str(tmp_path / "bad.yaml"), "--storage", f"sqlite:///{tmp_path / storage_name}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(os.listdir(tmp_path)) == before


def test_unwritable_directory(tmp_path_factory):
    # a directory in a place every user can reach, read and enter but not write; root ignores
    # permissions, so as root the check runs as the unprivileged user nobody (setpriv)
    top = Path(tempfile.mkdtemp(prefix="sec-hpo-ro-"))
    try:
        top.chmod(0o755)
        locked = top / "ro"
        locked.mkdir(mode=0o555)
        url = f"sqlite:///{locked / 's.db'}"
        if not os.access(locked, os.W_OK):
            with pytest.raises(InputError, match="not writable"):
                storage.check_writable(url)
            return
        code = ("from hpo.execution import storage\n"
                f"try:\n    storage.check_writable({url!r})\nexcept Exception as exc:\n    print(exc)")
        done = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c",
                               code], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                              cwd=top, timeout=120)
        assert "is not writable" in done.stdout, done.stdout + done.stderr
    finally:
        shutil.rmtree(top)


def test_fingerprint_ignores_budget_sampler_and_workers(tmp_path):
    base = study_definition.load_definition(pi_study(tmp_path / "a.yaml"))
    other = study_definition.load_definition(pi_study(tmp_path / "b.yaml", trials=50, workers=4,
                                             sampler={"name": "random"}, pruner={"name": "none"}))
    assert study_fingerprint.fingerprint(base) == study_fingerprint.fingerprint(other)
    changed = study_definition.load_definition(pi_study(tmp_path / "c.yaml", episodes=3))
    assert study_fingerprint.fingerprint(changed) != study_fingerprint.fingerprint(base)
    assert study_definition.parse_definition(base.to_dict()) == base


def test_locked_database_is_retried():
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise sqlite3.OperationalError("database is locked")
        return "ok"

    assert sqlite.retry_locked(flaky) == "ok" and len(calls) == 3
    with pytest.raises(sqlite3.OperationalError, match="no such table"):
        sqlite.retry_locked(lambda: (_ for _ in ()).throw(sqlite3.OperationalError("no such table")))


def test_diverged_trials_are_pruned_or_failed_with_the_reason():
    study = optuna.create_study(direction="maximize")
    study.optimize(lambda trial: study_problem.diverged(trial, "loss is nan", "prune"), n_trials=1)
    study.optimize(lambda trial: study_problem.diverged(trial, "loss is inf", "fail"), n_trials=1)
    pruned, failed = study.trials
    assert pruned.state == TrialState.PRUNED and pruned.user_attrs["diverged"] == "loss is nan"
    assert failed.state == TrialState.FAIL and failed.user_attrs["diverged"] == "loss is inf"


def broken_objective(trial):
    trial.suggest_float("x", 0, 1)
    raise TypeError("a bug")


def test_code_error_halts_the_study(tmp_path):
    url = url_of(tmp_path)
    policy = lease.LeasePolicy(heartbeat_s=1, grace_s=5)
    study = storage.create_study(storage.open_storage(url, create=True, **policy.storage_options()), "broken")
    run = dict(budget=5, policy=policy, trial_seed=lambda number: number, signals=pool.StopSignals())
    with pytest.raises(TypeError, match="a bug"):
        workers.run_trials(pool.Worker(0), study, broken_objective, **run)
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.WAITING]
    assert trials[0].user_attrs["fail_reason"] == "code error: TypeError: a bug"
    assert trials[1].params == trials[0].params
    assert "TypeError: a bug" in study.user_attrs[workers.HALTED_ATTR]
    # a halted study runs nothing until resume clears the flag
    workers.run_trials(pool.Worker(0), study, broken_objective, **run)
    assert len(study.get_trials()) == 2


def test_a_trial_taken_over_while_it_ran_is_dropped_not_fatal(tmp_path):
    policy = lease.LeasePolicy(heartbeat_s=1, grace_s=5)
    study = storage.create_study(storage.open_storage(url_of(tmp_path), create=True, **policy.storage_options()), "s")

    def objective(trial):
        x = trial.suggest_float("x", 0, 1)
        if trial.number == 0:       # what a reaper in another process does to a trial it thinks stale
            frozen = study.get_trials()[0]
            assert lease.mark_failed(study, frozen, "no heartbeat")
            lease.requeue(study, frozen, policy=policy, reason="no heartbeat")
        return x

    workers.run_trials(pool.Worker(0), study, objective, budget=2, policy=policy, trial_seed=lambda n: n,
                       signals=pool.StopSignals())
    states = [t.state for t in study.get_trials()]
    assert states[0] == TrialState.FAIL and states.count(TrialState.COMPLETE) == 2
    assert study.get_trials()[1].params == study.get_trials()[0].params


def raise_in_worker(worker):
    raise ValueError(f"worker {worker.index} failed")


@pytest.mark.slow
def test_pool_reports_a_worker_error():
    with pytest.raises(pool.WorkerError, match="worker-0"):
        pool.run_pool(raise_in_worker, 1)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
def test_dead_local_pid_is_stale_at_once(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    holder = lease.Holder.current(0)
    dead = lease.Holder(0, holder.host, child.pid, holder.process_key)
    assert holder.is_local() and holder.is_alive()
    assert not dead.is_alive()
    policy = lease.LeasePolicy(heartbeat_s=1, grace_s=60)
    study = storage.create_study(storage.open_storage(url_of(tmp_path), create=True, **policy.storage_options()), "s")
    trial = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
    for key, value in dead.attrs().items():
        trial.set_user_attr(key, value)
    trial.set_user_attr("seed", 7)
    reasons = [reason for _, reason in lease.stale_trials(study, policy)]
    assert reasons == [f"worker 0 (pid {child.pid} on {holder.host}) is gone"]
    assert lease.reap_stale(study, policy) == [0]
    failed, retry = study.get_trials()
    assert (failed.state, retry.state) == (TrialState.FAIL, TrialState.WAITING)
    assert retry.params == failed.params and retry.user_attrs["seed"] == 7 and "pid" not in retry.user_attrs
    assert lease.reap_stale(study, policy) == []


@pytest.mark.slow
def test_agent_study_with_the_paper_trial(tmp_path):
    definition = {"benchmark": "grid", "method": "sec-ddpg", "budget_steps": 300, "evaluations": 2, "trials": 2,
                  "workers": 1, "search": ["learning_rate", "gamma", "lr_decay_end", "final_learning_rate",
                                           "integrator_gain"],
                  "fixed": {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16,
                            "batch_size": 16, "train_freq": 50, "episode_steps": 150, "learning_starts": 50},
                  "objective": {"options": {"episodes": 1, "episode_steps": 100}}}
    path = tmp_path / "sec.yaml"
    path.write_text(yaml.safe_dump(definition))
    study_engine.launch(path, storage_url=url_of(tmp_path), enqueue_paper=True)
    trials = load(tmp_path, "sec").get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    paper = schema.paper_config("grid", "sec-ddpg")
    config = search.config_from_params(trials[0].params, "sec-ddpg", definition["fixed"])
    for name in definition["search"]:
        assert config[name] == pytest.approx(paper[name], rel=1e-9)
    assert sorted(trials[1].intermediate_values) == [150, 300]
    # one seed from the default tuning pool, its metrics and the budget it spent on the trial
    pool = load(tmp_path, "sec").user_attrs["seed_pool"]
    assert len(trials[1].user_attrs["seeds"]) == 1 and pool["low"] <= trials[1].user_attrs["seeds"][0] <= pool["high"]
    assert trials[1].user_attrs["seed_mean_reward"] == [trials[1].value]
    # evaluations: 2 = one at step 150, the last at the end (100 test steps each)
    assert trials[1].user_attrs["train_steps"] == 300 and trials[1].user_attrs["eval_steps"] == 2 * 100
    run_file = study_results.best("sec", out=tmp_path / "best.yaml", storage_url=url_of(tmp_path))
    spec, seed = runfile.load_run_file(run_file)
    assert seed == max(trials, key=lambda t: t.value).user_attrs["seeds"][0]     # `train --config` re-trains it
    assert spec.steps == 300 and spec.config["critic_neurons"] == 16


SHIPPED_STUDIES = sorted((REPO / "studies" / "search").glob("*.yaml"))


def test_the_shipped_study_definitions_are_found():
    assert {"grid_pi", "demo_grid_sec", "grid_sec", "drive_sec"} <= {path.stem for path in SHIPPED_STUDIES}


@pytest.mark.parametrize("path", SHIPPED_STUDIES, ids=lambda path: path.stem)
def test_study_definitions_under_studies_are_valid(path):
    definition = study_definition.load_definition(path)
    assert definition.searched
    definition.problem.paper_params(definition)


@pytest.mark.parametrize("benchmark", ["grid", "drive"])
def test_the_equal_tuning_twins_differ_only_in_the_method_and_its_sec_fields(benchmark):
    sec, ddpg = (study_definition.load_definition(REPO / "studies" / "search" / f"equal_{benchmark}_{m}.yaml")
                 for m in ("sec", "ddpg"))
    assert (sec.method, ddpg.method) == ("sec-ddpg", "ddpg")
    sec_only = {f.name for f in schema.FIELDS.values() if f.methods == schema.SEC_ONLY}
    assert set(sec.searched) - sec_only == set(ddpg.searched) and sec_only <= set(sec.searched)
    for key in ("benchmark", "trials", "workers", "seed", "sampler", "pruner", "objectives", "lease"):
        assert getattr(sec, key) == getattr(ddpg, key), key
    for key in ("algo", "engine", "budget_steps", "evaluations", "fixed"):
        assert getattr(sec.problem, key) == getattr(ddpg.problem, key), key
    assert sec.seeds_of(sec.trial_seed(5)) == ddpg.seeds_of(ddpg.trial_seed(5))     # the same tuning seeds
