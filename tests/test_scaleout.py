"""Scale-out: sweeps and studies on the dask executor (a LocalCluster of 2 worker processes), sweep
workers on the real PostgreSQL server (tests/postgres_server.py) with kill -9, SIGTERM and resume,
and `storage copy` of a sweep. Tiny networks and budgets (test_sweeps' run file)."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from optuna.trial import TrialState

from envs.errors import InputError
from hpo.cli.main import main
from hpo.execution import lease, storage
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps import results as sweep_results

from helpers import REPO, assert_same_trials, per_seed, pi_study, trials_per_cell
from helpers import command as cli
from helpers import sweep_run_file as run_file

pytestmark = pytest.mark.slow
SEEDS = "0-1"


def dask_or_skip():
    pytest.importorskip("distributed", reason="dask.distributed is not installed (pip install 'dask[distributed]')")


def sweep_args(tmp_path: Path, url: str, name: str, seeds: str = SEEDS, **extra) -> dict:
    return dict(source=str(run_file(tmp_path)), methods=["sec-ddpg", "ddpg"], seeds=seeds, workers=2, name=name,
                test_cases=["steady-state"], storage_url=url, root=tmp_path / name, progress=False, **extra)


def running_cells(url: str, name: str, attr: str) -> list:
    """RUNNING cells that have trained a while and record `attr` (none while the sweep is made: [])."""
    try:
        study = storage.load_study(storage.open_storage(url), name)
    except InputError:
        return []
    return [t for t in study.get_trials(states=(TrialState.RUNNING,)) if attr in t.user_attrs
            and t.user_attrs.get("progress_steps", 0) > 0]


def wait_for(condition, timeout_s: float = 240.0, what: str = "the sweep to get there"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted sweep of 2 methods x 2 seeds with the local executor, on SQLite."""
    tmp_path = tmp_path_factory.mktemp("reference")
    url = f"sqlite:///{tmp_path / 'ref.db'}"
    sweep_engine.run(**sweep_args(tmp_path, url, "ref"))
    return url, per_seed(url, "ref")


@pytest.mark.dask
def test_a_sweep_on_dask_gives_the_per_seed_metrics_of_the_local_executor(reference, tmp_path):
    dask_or_skip()
    url = f"sqlite:///{tmp_path / 'd.db'}"
    sweep_engine.run(**sweep_args(tmp_path, url, "d"), executor="dask")
    assert per_seed(url, "d") == reference[1]
    cells = trials_per_cell(url, "d")
    assert all(len(trials) == 1 and trials[0].state == TrialState.COMPLETE for trials in cells.values())
    # the objectives ran in dask's worker processes; this process held the trials
    assert {t.user_attrs["pid"] for trials in cells.values() for t in trials} == {os.getpid()}
    assert os.getpid() not in {t.user_attrs["dask_pid"] for trials in cells.values() for t in trials}


@pytest.mark.dask
def test_killing_a_dask_worker_mid_cell_then_resume_trains_nothing_twice(reference, tmp_path):
    dask_or_skip()
    url = f"sqlite:///{tmp_path / 'k.db'}"
    driver = cli(tmp_path, "sweep", "run", "--config", str(run_file(tmp_path)), "--methods", "sec-ddpg", "ddpg",
                 "--seeds", SEEDS, "--workers", "2", "--name", "k", "--testcases", "steady-state",
                 "--root", str(tmp_path / "k"), "--no-progress", "--executor", "dask", "--storage", url)
    victim = wait_for(lambda: running_cells(url, "k", "dask_pid"), what="a cell training on a dask worker")[0]
    os.kill(victim.user_attrs["dask_pid"], signal.SIGKILL)
    _, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err

    sweep_engine.resume("k", storage_url=url, progress=False)
    cells = trials_per_cell(url, "k")
    # dask ran the killed cell's objective again on a live worker, under the same trial
    assert all(len(trials) == 1 and trials[0].state == TrialState.COMPLETE for trials in cells.values())
    again = cells[victim.user_attrs["cell"]["key"]][0]
    assert again.number == victim.number and again.user_attrs["dask_pid"] != victim.user_attrs["dask_pid"]
    assert len({t.user_attrs["run_dir"] for trials in cells.values() for t in trials}) == len(cells) == 4
    assert per_seed(url, "k") == reference[1]


@pytest.mark.dask
def test_a_cell_whose_dask_workers_die_too_often_is_failed_requeued_and_trained_once_more(reference, tmp_path):
    """With allowed-failures 0 the scheduler gives the killed cell up at once (KilledWorker): the
    driver fails that trial with the reason, re-queues the cell, and the sweep still completes."""
    dask_or_skip()
    url = f"sqlite:///{tmp_path / 'g.db'}"
    driver = subprocess.Popen(
        [sys.executable, "-m", "hpo.cli", "sweep", "run", "--config", str(run_file(tmp_path)), "--methods",
         "sec-ddpg", "ddpg", "--seeds", SEEDS, "--workers", "2", "--name", "g", "--testcases", "steady-state",
         "--root", str(tmp_path / "g"), "--no-progress", "--executor", "dask", "--storage", url],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(REPO), "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"})
    victim = wait_for(lambda: running_cells(url, "g", "dask_pid"), what="a cell training on a dask worker")[0]
    os.kill(victim.user_attrs["dask_pid"], signal.SIGKILL)
    _, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err

    cells = trials_per_cell(url, "g")
    lost = cells.pop(victim.user_attrs["cell"]["key"])
    assert [t.state for t in lost] == [TrialState.FAIL, TrialState.COMPLETE]
    assert lost[0].number == victim.number and "dask gave trial" in lost[0].user_attrs["fail_reason"]
    assert all(len(trials) == 1 and trials[0].state == TrialState.COMPLETE for trials in cells.values())
    assert not storage.load_study(storage.open_storage(url), "g").get_trials(
        states=(TrialState.RUNNING, TrialState.WAITING))
    assert per_seed(url, "g") == reference[1]


@pytest.mark.dask
def test_a_study_on_dask_keeps_its_exact_budget(tmp_path):
    dask_or_skip()
    url = f"sqlite:///{tmp_path / 's.db'}"
    assert main(["study", "launch", str(pi_study(tmp_path / "pi.yaml", trials=6)), "--name", "pi",
                 "--executor", "dask", "--storage", url]) == 0
    trials = storage.load_study(storage.open_storage(url), "pi").get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert len(complete) == 6 and len({tuple(sorted(t.params.items())) for t in complete}) == 6
    assert all("dask_pid" in t.user_attrs and "seed_mean_reward_noise_free" in t.user_attrs for t in complete)


@pytest.mark.postgres
def test_two_sweep_workers_on_postgres_survive_kill_9_and_sigterm(reference, tmp_path, postgres_url):
    sweep_engine.run(**sweep_args(tmp_path, postgres_url, "p", seeds="0-2"), create_only=True)
    first, second = (cli(tmp_path, "sweep", "worker", "p", "--index", str(i), "--storage", postgres_url)
                     for i in (0, 1))

    def done_and_running():
        cells = trials_per_cell(postgres_url, "p")
        done = [key for key, trials in cells.items() if trials[-1].state == TrialState.COMPLETE]
        running = running_cells(postgres_url, "p", "pid")
        return (done, running) if done and {t.user_attrs["pid"] for t in running} == {first.pid, second.pid} else None

    done, running = wait_for(done_and_running, what="a finished cell and both workers mid-cell")
    by_pid = {t.user_attrs["pid"]: t for t in running}
    os.kill(first.pid, signal.SIGKILL)
    os.kill(second.pid, signal.SIGTERM)
    _, err = second.communicate(timeout=120)
    assert second.returncode == 143 and "failed and re-queued" in err, err   # 128 + SIGTERM, as a shell says
    first.communicate(timeout=30)

    sweep_engine.resume("p", storage_url=postgres_url, progress=False)
    trials = {t.number: t for t in storage.load_study(storage.open_storage(postgres_url), "p").get_trials()}
    cells = trials_per_cell(postgres_url, "p")
    assert len(cells) == 6 and all(ts[-1].state == TrialState.COMPLETE for ts in cells.values())
    assert all(len(cells[key]) == 1 for key in done)          # finished cells were not trained again
    for pid, reason in ((first.pid, "is gone"), (second.pid, "interrupted by SIGTERM")):
        stopped = trials[by_pid[pid].number]
        assert stopped.state == TrialState.FAIL and reason in stopped.user_attrs["fail_reason"]
        retries = [t for t in trials.values() if lease.retried_from(t) == stopped.number]
        assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    assert {k: v for k, v in per_seed(postgres_url, "p").items() if k[1] in (0, 1)} == reference[1]


@pytest.mark.postgres
def test_storage_copy_of_a_sweep_to_postgres_and_back_keeps_every_cell(reference, tmp_path, postgres_url):
    url, _ = reference
    back_url = f"sqlite:///{tmp_path / 'back.db'}"
    assert main(["storage", "copy", url, postgres_url, "--study", "ref"]) == 0
    assert main(["storage", "copy", postgres_url, back_url]) == 0
    original = sweep_results.results("ref", storage_url=url)
    for copy_url in (postgres_url, back_url):
        copy = sweep_results.results("ref", storage_url=copy_url)
        assert copy.cells.equals(original.cells) and copy.baseline == original.baseline
        assert_same_trials(storage.load_study(storage.open_storage(copy_url), "ref").get_trials(),
                           storage.load_study(storage.open_storage(url), "ref").get_trials())
        assert sweep_results.status("ref", storage_url=copy_url).runs == sweep_results.status("ref",
                                                                                              storage_url=url).runs


def test_study_workers_started_on_a_created_study_run_it_to_its_budget(tmp_path):
    url = f"sqlite:///{tmp_path / 'w.db'}"
    # trials long enough that the later of the two workers starts before the first has run them all
    path = pi_study(tmp_path / "pi.yaml", trials=6, episodes=2, episode_steps=4000)
    assert main(["study", "launch", str(path), "--name", "pi", "--create-only", "--storage", url]) == 0
    assert storage.load_study(storage.open_storage(url), "pi").get_trials() == []
    workers = [cli(tmp_path, "study", "worker", "pi", "--index", str(i), "--storage", url) for i in (0, 1)]
    for worker in workers:
        _, err = worker.communicate(timeout=300)
        assert worker.returncode == 0, err
    trials = storage.load_study(storage.open_storage(url), "pi").get_trials()
    assert [t.state for t in trials].count(TrialState.COMPLETE) == 6
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert {t.user_attrs["pid"] for t in trials} == {w.pid for w in workers}


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def any_url(request, tmp_path):
    if request.param == "postgres":
        return request.getfixturevalue("postgres_url")
    return f"sqlite:///{tmp_path / 'q.db'}"


def test_two_workers_never_take_the_same_queued_trial(any_url):
    """optuna's ask (WAITING -> RUNNING) is a read-check-write: it must run in one transaction."""
    import collections
    import threading

    study = storage.create_study(storage.open_storage(any_url, create=True), "q")
    for i in range(120):
        study.enqueue_trial({}, user_attrs={"i": i})
    takers = collections.defaultdict(list)

    def take(worker: int) -> None:
        mine = storage.load_study(storage.open_storage(any_url), "q")
        for _ in range(60):
            takers[mine.ask().number].append(worker)

    threads = [threading.Thread(target=take, args=(k,)) for k in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert {number: who for number, who in takers.items() if len(who) > 1} == {}
    assert sorted(takers) == list(range(120))
