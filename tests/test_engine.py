"""`engine: batched` for studies and sweeps: the same agents and metrics as the sb3 engine, the
seeds of a trial or the cells of a sweep trained as one batch; divergence, kill -9 and resume;
what the engine cannot do refused in one line. Tiny networks, a few hundred steps, grid only.

Tolerance (FLOAT32 of tests/helpers.py, atol 1e-6, rtol 1e-5): the engine trains the agent
stable-baselines3 trains, op for op in float32; its whole-training test with K = 1 matches SB3's
parameters within FLOAT32 (the actor's single-row rollout product may round differently in the
last float32 bit). A metric is a smooth function of those parameters over a short closed-loop
test case, so it inherits a difference of the same relative size; the same tolerance holds.
"""
import os
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from optuna.trial import TrialState

from hpo.agents.batched import training as batched_training
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.rundir import RunDirectory, read_run_record
from hpo.cli.main import main
from hpo.cli.options import DEVICE_ENV
from hpo.execution import pool, storage, workers
from hpo.studies import definition as study_definition
from hpo.studies import store as study_store
from hpo.studies.store import store_definition
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps import results as sweep_results
from reports.tuning import sweep_budget

from helpers import FLOAT32, LR_FLOOR, kill_9_and_list_finished, trials_per_cell, url_of
from helpers import TINY_SWEEP_CONFIG as TINY
from helpers import sweep_command as cli
from helpers import sweep_run_file as run_file

pytestmark = pytest.mark.slow
METHODS = ["sec-ddpg", "ddpg"]


def sweep(tmp_path: Path, name: str, engine: str, **extra) -> sweep_results.SweepStatus:
    return sweep_engine.run(source=str(run_file(tmp_path)), methods=METHODS, seeds="0-2", workers=1, name=name,
                      test_cases=["steady-state"], storage_url=url_of(tmp_path), root=tmp_path / name,
                      progress=False, engine=engine, **extra)


def metrics(tmp_path: Path, name: str) -> dict[tuple[str, int], np.ndarray]:
    """(method, seed) -> every steady-state metric of the done cells."""
    cells = sweep_results.results(name, storage_url=url_of(tmp_path)).cells
    cells = cells[cells["state"] == "done"]
    columns = sorted(c for c in cells.columns if c.startswith("steady-state:"))
    return {(row["method"], row["seed"]): row[columns].to_numpy(float) for _, row in cells.iterrows()}


def assert_same_metrics(actual: dict, expected: dict) -> None:
    assert actual.keys() == expected.keys()
    for key in expected:
        np.testing.assert_allclose(actual[key], expected[key], err_msg=str(key), **FLOAT32)


@pytest.fixture(scope="module")
def two_sweeps(tmp_path_factory):
    """The same sweep of 2 methods x 3 seeds, trained by each engine."""
    tmp_path = tmp_path_factory.mktemp("sweeps")
    sweep(tmp_path, "sb3", "sb3")
    sweep(tmp_path, "bat", "batched")
    return tmp_path


# --- sweeps ---------------------------------------------------------------------------------------

def test_a_batched_drive_sweep_equals_the_sb3_sweep(tmp_path):
    """The drive on its vector plant: each seed's cell the sb3 engine's, every test case."""
    path = tmp_path / "drive.yaml"
    path.write_text(yaml.safe_dump({"benchmark": "drive", "method": "sec-ddpg", "steps": 300, "config": TINY}))
    for engine in ("sb3", "batched"):
        sweep_engine.run(source=str(path), methods=["sec-ddpg"], seeds="0-1", workers=1, name=engine,
                         test_cases=["steady-state", "reference-changes"], storage_url=url_of(tmp_path),
                         root=tmp_path / engine, progress=False, engine=engine)
    reference, together = metrics(tmp_path, "sb3"), metrics(tmp_path, "batched")
    assert len(reference) == 2
    assert_same_metrics(together, reference)


def test_a_population_sweep_mixes_methods_and_equals_its_cells_trained_alone(two_sweeps, tmp_path):
    """engine population: the 6 cells (SEC-DDPG and DDPG: other observation sizes) as one
    population store the same floats as each cell trained alone (a population of one), and the
    sb3 engine's metrics within float32 round-off."""
    sweep(tmp_path, "pop", "population")
    sweep(tmp_path, "alone", "population", batch_size=1)
    together, alone = metrics(tmp_path, "pop"), metrics(tmp_path, "alone")
    assert len(together) == 6 and together.keys() == alone.keys()
    for key in together:
        np.testing.assert_array_equal(together[key], alone[key], err_msg=str(key))
    reference = metrics(two_sweeps, "sb3")
    assert together.keys() == reference.keys()
    for key in reference:     # a member against SB3: float32 round-off, as for population studies
        np.testing.assert_allclose(together[key], reference[key], rtol=1e-4, atol=1e-7, err_msg=str(key))
    for trials in trials_per_cell(url_of(tmp_path), "pop").values():
        trial = trials[-1]
        assert trial.state == TrialState.COMPLETE and len(trial.user_attrs["batch"]) == 6
        assert trial.user_attrs["progress_steps"] == 300     # the population reported each cell's progress
        status = RunDirectory(trial.user_attrs["run_dir"]).status()
        assert status["engine"] == "population" and status["population"]["members"] == 6
    _, definition = study_store.open_study(url_of(tmp_path), "pop", read_only=True)
    assert definition.problem.engine == "population"


def test_a_batched_sweep_equals_the_sb3_sweep(two_sweeps):
    tmp_path = two_sweeps
    reference, together = metrics(tmp_path, "sb3"), metrics(tmp_path, "bat")
    assert len(reference) == 6
    assert_same_metrics(together, reference)
    # the seeds of a method were one batch: one run directory per cell, each a batched run
    for trials in trials_per_cell(url_of(tmp_path), "bat").values():
        assert [t.state for t in trials] == [TrialState.COMPLETE]
        trial = trials[0]
        assert len(trial.user_attrs["batch"]) == 3
        assert trial.user_attrs["progress_steps"] == 300     # the batch reported its progress to the end
        run = RunDirectory(trial.user_attrs["run_dir"])
        assert run.status()["engine"] == "batched" and run.status()["batch_seeds"] == [0, 1, 2]
        assert {"cell.json", "COMPLETE", "model.zip"} <= {p.name for p in run.path.iterdir()}
    status = sweep_results.status("bat", storage_url=url_of(tmp_path))
    assert {m: c["done"] for m, c in status.counts.items()} == {"sec-ddpg": 3, "ddpg": 3}
    # the sweep keeps its engine; its agents are normal run directories
    _, definition = study_store.open_study(url_of(tmp_path), "bat", read_only=True)
    assert (definition.problem.engine, definition.problem.batch_size) == ("batched", 8)
    assert main(["evaluate", "--agent", status.runs[0]["run_dir"], "--testcase", "steady-state"]) == 0
    # each cell's trial lasts its whole batch: the report's budget counts a batch's CPU time once,
    # the worker's CPU seconds (not the wall time, which a shared machine stretches)
    cells = sweep_results.results("bat", storage_url=url_of(tmp_path)).cells
    assert cells["batch_cells"].tolist() == [3] * 6
    spread = cells.groupby("method")["cpu_s"].agg(["min", "max"])
    assert (spread["min"] > 0).all() and (spread["max"] < 1.1 * spread["min"]).all()    # each its batch's
    budget = sweep_budget(SimpleNamespace(cells=cells, problem=definition.problem))
    assert budget["cpu_hours"] == pytest.approx(cells.groupby("method")["cpu_s"].mean().sum() / 3600)


def test_diverged_seeds_fail_alone_and_the_rest_of_the_batch_is_trained_again(two_sweeps, tmp_path, monkeypatch):
    real = batched_training.train_batched_into
    batches = []

    def seed_1_diverges(spec, seeds, run_dirs, **options):
        batches.append(list(seeds))
        if 1 in seeds:
            raise TrainingDiverged("seeds [1]: non-finite loss (after 120 steps)", seeds=[1])
        return real(spec, seeds, run_dirs, **options)

    monkeypatch.setattr(batched_training, "train_batched_into", seed_1_diverges)
    # the cells run in this process, where the stand-in applies
    sweep(tmp_path, "d", "batched", create_only=True)
    study, definition = study_store.open_study(url_of(tmp_path), "d")
    workers.run_trials(pool.Worker(0), study, definition.problem.objective(definition),
                       budget=definition.trials, policy=definition.lease, trial_seed=definition.trial_seed,
                       queued_only=True, signals=pool.StopSignals())
    assert batches == [[0, 1, 2], [0, 2]] * 2        # per method: the batch, then without seed 1
    status = sweep_results.status("d", storage_url=url_of(tmp_path))
    failed = [r for r in status.runs if r["state"] == "failed"]
    assert sorted((r["method"], r["seed"]) for r in failed) == [("ddpg", 1), ("sec-ddpg", 1)]
    assert all(r["error"] == "TrainingDiverged: seeds [1]: non-finite loss (after 120 steps)" for r in failed)
    expected = {key: value for key, value in metrics(two_sweeps, "sb3").items() if key[1] != 1}
    assert_same_metrics(metrics(tmp_path, "d"), expected)


def test_two_resumes_at_once_claim_disjoint_batches(two_sweeps, tmp_path):
    sweep(tmp_path, "c", "batched", create_only=True)
    resumes = [cli(tmp_path, "resume", "c", "--no-progress") for _ in range(2)]
    for process in resumes:
        _, err = process.communicate(timeout=300)
        assert process.returncode == 0, err
    cells = trials_per_cell(url_of(tmp_path), "c")
    assert len(cells) == 6
    assert all([t.state for t in trials] == [TrialState.COMPLETE] for trials in cells.values())
    # whichever worker claimed what, the batches partition the cells
    batches = [tuple(t.user_attrs.get("batch", [t.number])) for trials in cells.values() for t in trials]
    assert sorted(n for batch in set(batches) for n in batch) == sorted(t.number for t, in cells.values())
    assert_same_metrics(metrics(tmp_path, "c"), metrics(two_sweeps, "sb3"))


def test_kill_9_mid_batch_then_resume_completes_each_cell_once(two_sweeps, tmp_path):
    launcher = cli(tmp_path, "run", "--config", str(run_file(tmp_path)), "--methods", *METHODS, "--seeds", "0-2",
                   "--workers", "1", "--name", "k", "--testcases", "steady-state", "--root", str(tmp_path / "k"),
                   "--no-progress", "--engine", "batched", "--batch-size", "2")
    deadline = time.monotonic() + 300
    done = running = 0
    # a batch done, the next one running: kill it there
    while time.monotonic() < deadline and not (done >= 2 and running):
        time.sleep(0.1)
        if (tmp_path / "studies.db").exists() and storage.study_exists(url_of(tmp_path), "k"):
            latest = [trials[-1] for trials in trials_per_cell(url_of(tmp_path), "k").values()]
            done = sum(t.state == TrialState.COMPLETE for t in latest)
            running = sum(t.state == TrialState.RUNNING and "batch" in t.user_attrs for t in latest)
    before = kill_9_and_list_finished(launcher, url_of(tmp_path), "k")
    assert 2 <= len(before) < 6, "the kill came too late to test anything"

    sweep_engine.resume("k", storage_url=url_of(tmp_path), progress=False)
    cells = trials_per_cell(url_of(tmp_path), "k")
    assert len(cells) == 6
    for key, trials in cells.items():
        assert [t.state for t in trials].count(TrialState.COMPLETE) == 1 and trials[-1].state == TrialState.COMPLETE
        if key in before:
            assert [t.number for t in trials] == [before[key]]      # nothing finished was trained again
    assert_same_metrics(metrics(tmp_path, "k"), metrics(two_sweeps, "sb3"))
    # resume kept the sweep's engine
    assert all(RunDirectory(trials[-1].user_attrs["run_dir"]).status()["engine"] == "batched"
               for trials in cells.values())


# --- studies --------------------------------------------------------------------------------------

def agent_study(tmp_path: Path, engine: str, **extra) -> Path:
    data = {"benchmark": "grid", "method": "sec-ddpg", "engine": engine, "budget_steps": 300, "trials": 1,
            "search": ["learning_rate", "gamma"], "fixed": {**TINY, **LR_FLOOR},
            "objective": {"options": {"episodes": 1, "episode_steps": 100}, "seeds_per_trial": 3,
                          "seed_pool": "0-9"},
            "lease": {"heartbeat_s": 1, "grace_s": 5}, **extra}
    path = tmp_path / f"{engine}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def one_trial(tmp_path: Path, path: Path, name: str):
    """Create study `name` of `path` with one enqueued trial and run it in this process."""
    definition = study_definition.load_definition(path)
    opened = storage.open_storage(url_of(tmp_path), create=True, **definition.lease.storage_options())
    study = storage.create_study(opened, name, definition.directions)
    store_definition(study, definition, str(path), {})
    study.enqueue_trial({"learning_rate": 1e-3, "gamma": 0.9})
    study, definition = study_store.open_study(url_of(tmp_path), name)
    workers.run_trials(pool.Worker(0), study, definition.problem.objective(definition), budget=1,
                       policy=definition.lease, trial_seed=definition.trial_seed, signals=pool.StopSignals())
    return study.get_trials()[0]


@pytest.mark.parametrize("benchmark", ["grid", "drive"])
def test_a_batched_study_trial_stores_the_sb3_engines_per_seed_values(tmp_path, benchmark):
    reference = one_trial(tmp_path, agent_study(tmp_path, "sb3", benchmark=benchmark), "sb3")
    together = one_trial(tmp_path, agent_study(tmp_path, "batched", benchmark=benchmark), "batched")
    assert reference.state == together.state == TrialState.COMPLETE
    assert together.user_attrs["seeds"] == reference.user_attrs["seeds"] and len(reference.user_attrs["seeds"]) == 3
    for attr in ("seed_mean_reward", "seed_mean_reward_noise_free", "seed_rms_error"):
        np.testing.assert_allclose(together.user_attrs[attr], reference.user_attrs[attr], err_msg=attr, **FLOAT32)
    assert together.value == pytest.approx(reference.value, **{"abs": 1e-6, "rel": 1e-5})
    # each seed's score is its learning curve's last point, at the same steps
    assert together.intermediate_values.keys() == reference.intermediate_values.keys() == {300, 600, 900}
    for attr in ("train_steps", "eval_steps"):
        assert together.user_attrs[attr] == reference.user_attrs[attr]
    # the engine is part of the fingerprint
    fingerprints = [storage.load_study(storage.open_storage(url_of(tmp_path)), name).user_attrs["fingerprint"]
                    for name in ("sb3", "batched")]
    assert fingerprints[0] != fingerprints[1]


def test_a_diverged_seed_ends_a_batched_trial_as_it_ends_an_sb3_trial(tmp_path, monkeypatch):
    """The trial is pruned with the reason at the first diverged seed; the seeds before it are scored."""
    definition = study_definition.load_definition(agent_study(tmp_path, "batched"))
    seeds = definition.seeds_of(definition.trial_seed(0))
    real, batches = batched_training.fit_batched, []

    def middle_seed_diverges(spec, left, **options):
        batches.append(list(left))
        if seeds[1] in left:
            raise TrainingDiverged(f"seeds [{seeds[1]}]: non-finite reward (after 200 steps)", seeds=[seeds[1]])
        return real(spec, left, **options)

    monkeypatch.setattr(batched_training, "fit_batched", middle_seed_diverges)
    trial = one_trial(tmp_path, agent_study(tmp_path, "batched"), "d")
    assert batches == [seeds, [seeds[0], seeds[2]]]
    assert trial.state == TrialState.PRUNED
    assert trial.user_attrs["diverged"] == f"seed {seeds[1]}: seeds [{seeds[1]}]: non-finite reward (after 200 steps)"
    assert trial.user_attrs["seeds"] == seeds and len(trial.user_attrs["seed_mean_reward"]) == 1


@pytest.mark.dask
def test_a_batched_study_on_dask_stores_what_the_local_executor_stores(tmp_path):
    pytest.importorskip("distributed")
    path = agent_study(tmp_path, "batched", search=["gamma", "tau"])   # the learning rate stays valid
    trials = {}
    for executor in ("local", "dask"):
        assert main(["study", "launch", str(path), "--name", executor, "--executor", executor,
                     "--storage", url_of(tmp_path)]) == 0
        [trials[executor]] = storage.load_study(storage.open_storage(url_of(tmp_path)), executor).get_trials()
    local, remote = trials["local"], trials["dask"]
    assert local.state == remote.state == TrialState.COMPLETE and "dask_pid" in remote.user_attrs
    assert remote.params == local.params and remote.user_attrs["seeds"] == local.user_attrs["seeds"]
    for attr in ("seed_mean_reward", "seed_mean_reward_noise_free", "seed_rms_error"):
        np.testing.assert_allclose(remote.user_attrs[attr], local.user_attrs[attr], err_msg=attr, **FLOAT32)


# --- the workers' device -----------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ["sb3", "batched"])
def test_sweep_workers_train_on_the_device_given(tmp_path, monkeypatch, engine):
    # "cpu:0" is a device this machine has that differs from the default "cpu" in the run record;
    # --device sets DEVICE_ENV in this process (the workers inherit it): restored after the test
    monkeypatch.setenv(DEVICE_ENV, "cpu")
    argv = ["sweep", "run", "--config", str(run_file(tmp_path)), "--methods", "ddpg", "--seeds", "0", "--name", "d",
            "--testcases", "steady-state", "--storage", url_of(tmp_path), "--root", str(tmp_path / "d"),
            "--workers", "1", "--no-progress", "--engine", engine, "--device", "cpu:0"]
    assert main(argv) == 0
    [trials] = trials_per_cell(url_of(tmp_path), "d").values()
    assert [t.state for t in trials] == [TrialState.COMPLETE]
    assert read_run_record(trials[0].user_attrs["run_dir"]).device == "cpu:0"


@pytest.mark.parametrize("argv", [["sweep", "run", "--name", "d", "--seeds", "0"], ["sweep", "worker", "d"],
                                  ["study", "launch", "x.yaml"], ["study", "worker", "x"],
                                  ["paper", "--scale", "demo", "--out", "p"]])
@pytest.mark.parametrize("device, message", [
    ("tpu", "device = 'tpu' is not allowed; use cpu, cuda or cuda:N"),
    ("cuda:99", "device = 'cuda:99': "),
])
def test_a_bad_device_is_refused_in_one_line_before_anything_is_written(tmp_path, capsys, monkeypatch, argv,
                                                                        device, message):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(DEVICE_ENV, device)       # from the environment, as a cluster's worker has it
    assert main(argv + ["--storage", url_of(tmp_path)] * (argv[0] != "paper")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    monkeypatch.delenv(DEVICE_ENV)
    assert main(argv + ["--device", device] + ["--storage", url_of(tmp_path)] * (argv[0] != "paper")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert os.listdir(tmp_path) == []


# --- refusals -------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra, message", [
    ({"evaluations": 2}, "evaluations = 2: engine batched trains to the end without intermediate evaluations"),
    ({"pruner": {"name": "wilcoxon"}}, "pruner.name = wilcoxon stops a trial between seeds"),
    ({"algo": "sac"}, "the batched engine trains algo ddpg, td3 only, got 'sac'"),
    ({"engine": "jax"}, "engine = 'jax' is not allowed"),
])
def test_a_study_the_engine_cannot_run_is_refused_in_one_line(tmp_path, capsys, extra, message):
    path = agent_study(tmp_path, "batched")
    data = yaml.safe_load(path.read_text())
    if "benchmark" in extra or "algo" in extra:
        data["fixed"] = {}
    path.write_text(yaml.safe_dump({**data, **extra}))
    assert main(["study", "launch", str(path), "--storage", url_of(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "studies.db").exists()


@pytest.mark.parametrize("engine, args, message", [
    ("batched", ["--executor", "dask"], "--executor dask: engine batched trains a batch of cells in one worker "
     "process"),
    ("population", ["--executor", "dask"], "--executor dask: engine population trains a batch of cells in one "
     "worker process"),
    ("batched", ["--batch-size", "0"], "--batch-size = 0 must be an integer in [1, 4096]"),
])
def test_a_sweep_the_engine_cannot_run_is_refused_in_one_line(tmp_path, capsys, engine, args, message):
    argv = ["sweep", "run", "--name", "r", "--seeds", "0-1", "--storage", url_of(tmp_path), "--root",
            str(tmp_path / "r"), "--engine", engine, *args]
    if "--config" not in args:
        argv += ["--config", str(run_file(tmp_path))]
    before = sorted(os.listdir(tmp_path))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(os.listdir(tmp_path)) == before
