"""Seed sweeps: cells trained once, kill -9 and resume, concurrent resumes, tuning seeds kept
apart from test seeds, failed cells, bad input. Tiny networks and budgets."""
import json
import os
import time
from pathlib import Path

import pytest
import yaml
from optuna.trial import TrialState

from envs.errors import InputError
from hpo.cli.main import main
from hpo.execution import storage
from hpo.studies import engine as study_engine
from hpo.studies import store as study_store
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps import results as sweep_results

from helpers import LR_FLOOR, kill_9_and_list_finished, per_seed, trials_per_cell, url_of
from helpers import TINY_SWEEP_CONFIG as TINY
from helpers import sweep_command as cli
from helpers import sweep_run_file as run_file

pytestmark = pytest.mark.slow


def sweep_args(tmp_path: Path, name: str, seeds: str = "0-3", **extra) -> dict:
    return dict(source=str(run_file(tmp_path)), methods=["sec-ddpg", "ddpg"], seeds=seeds, workers=2, name=name,
                test_cases=["steady-state"], storage_url=url_of(tmp_path), root=tmp_path / name, progress=False,
                **extra)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted sweep of 2 methods x 4 seeds."""
    tmp_path = tmp_path_factory.mktemp("reference")
    result = sweep_engine.run(**sweep_args(tmp_path, "ref"))
    return tmp_path, result


def test_uninterrupted_sweep_stores_every_cell(reference):
    tmp_path, result = reference
    assert {m: c["done"] for m, c in result.counts.items()} == {"sec-ddpg": 4, "ddpg": 4}
    results = sweep_results.results("ref", storage_url=url_of(tmp_path))
    cells = results.cells
    assert sorted(zip(cells["method"], cells["seed"])) == sorted((m, s) for m in ("sec-ddpg", "ddpg") for s in range(4))
    assert {"steady-state:mean_reward", "steady-state:mean_reward_noise_free", "steady-state:rms_error",
            "steady-state:offset_v_d", "steady-state:offset_v_q", "steady-state:offset_v_0"} <= set(cells.columns)
    for run_dir in cells["run_dir"]:
        run_dir = Path(run_dir)
        assert {"config.json", "curve.csv", "model.zip", "cell.json", "COMPLETE"} <= {p.name for p in run_dir.iterdir()}
        assert not run_dir.with_name(run_dir.name + ".partial").exists()
        record = json.loads((run_dir / "config.json").read_text())
        assert record["git_revision"] and record["versions"]["torch"]
    # the baseline once per sweep, and each trial's value is its steady-state metric
    assert results.baseline["steady-state"]["mean_reward"] == pytest.approx(-0.0274, abs=0.001)
    assert all(len(trials) == 1 and trials[0].state == TrialState.COMPLETE
               for trials in trials_per_cell(url_of(tmp_path), "ref").values())
    # status --json: a runs list of {method, seed, state, metrics}
    assert main(["sweep", "status", "ref", "--json", "--storage", url_of(tmp_path)]) == 0


def test_kill_9_midway_then_resume_trains_only_the_missing_cells(reference, tmp_path):
    ref_path, _ = reference
    args = sweep_args(tmp_path, "k")
    launcher = cli(tmp_path, "run", "--config", args["source"], "--methods", "sec-ddpg", "ddpg", "--seeds", "0-3",
                   "--workers", "2", "--name", "k", "--testcases", "steady-state", "--root", str(tmp_path / "k"),
                   "--no-progress")
    deadline = time.monotonic() + 120
    done = 0
    while time.monotonic() < deadline and done < 2:
        time.sleep(0.2)
        if (tmp_path / "studies.db").exists() and storage.study_exists(url_of(tmp_path), "k"):
            done = sum(t[-1].state == TrialState.COMPLETE for t in trials_per_cell(url_of(tmp_path), "k").values())
    before = kill_9_and_list_finished(launcher, url_of(tmp_path), "k")
    assert 2 <= len(before) < 8, "the kill came too late to test anything"

    sweep_engine.resume("k", storage_url=url_of(tmp_path), progress=False)
    cells = trials_per_cell(url_of(tmp_path), "k")
    for key, number in before.items():
        assert [t.number for t in cells[key]] == [number]        # finished cells were not trained again
    unfinished = {key: (trials[-1].state.name, trials[-1].user_attrs.get("error")) for key, trials in cells.items()
                  if trials[-1].state != TrialState.COMPLETE}
    assert not unfinished and len(cells) == 8, unfinished
    assert per_seed(url_of(tmp_path), "k") == per_seed(url_of(ref_path), "ref")


def test_two_resumes_at_once_never_train_a_cell_twice(tmp_path):
    sweep_engine.run(**sweep_args(tmp_path, "c", seeds="0-2"), create_only=True)
    first, second = cli(tmp_path, "resume", "c", "--no-progress"), cli(tmp_path, "resume", "c", "--no-progress")
    for process in (first, second):
        _, err = process.communicate(timeout=300)
        assert process.returncode == 0, err
    cells = trials_per_cell(url_of(tmp_path), "c")
    assert len(cells) == 6
    assert all(len(trials) == 1 and trials[0].state == TrialState.COMPLETE for trials in cells.values())


def test_a_failing_cell_is_recorded_and_does_not_stop_the_sweep(tmp_path, monkeypatch):
    from hpo.sweeps import cell as cell_module

    real = cell_module.CellObjective._train_and_score

    def flaky(self, trial, cell, final):
        if cell.seed == 1 and cell.method == "ddpg":
            raise RuntimeError("disk on fire")
        return real(self, trial, cell, final)

    monkeypatch.setattr(cell_module.CellObjective, "_train_and_score", flaky)
    args = sweep_args(tmp_path, "f", seeds="0-1")
    args["workers"] = 1
    # run the cells in this process so the monkeypatch applies
    sweep_engine.run(**args, create_only=True)
    study, definition = study_store.open_study(url_of(tmp_path), "f")
    from hpo.execution import pool, workers
    workers.run_trials(pool.Worker(0), study, definition.problem.objective(definition), budget=definition.trials,
                       policy=definition.lease, trial_seed=definition.trial_seed, queued_only=True,
                       signals=pool.StopSignals())
    status = sweep_results.status("f", storage_url=url_of(tmp_path))
    assert status.counts == {"sec-ddpg": {"done": 2, "running": 0, "failed": 0, "pending": 0},
                             "ddpg": {"done": 1, "running": 0, "failed": 1, "pending": 0}}
    failed = [r for r in status.runs if r["state"] == "failed"]
    assert failed[0]["seed"] == 1 and "RuntimeError: disk on fire" in failed[0]["error"]
    assert "failed: ddpg seed 1" in status.text()
    # resume retries it (without the fault now)
    monkeypatch.setattr(cell_module.CellObjective, "_train_and_score", real)
    assert sweep_engine.resume("f", storage_url=url_of(tmp_path), progress=False).counts["ddpg"]["done"] == 2


def test_a_sweep_from_a_study_refuses_its_tuning_seeds(tmp_path, capsys):
    definition = {"benchmark": "grid", "method": "sec-ddpg", "budget_steps": 300, "trials": 2, "workers": 1,
                  "seed": 5, "search": ["learning_rate", "gamma"], "fixed": {**TINY, **LR_FLOOR},
                  "objective": {"options": {"episodes": 1, "episode_steps": 100}, "seed_pool": "5-9"}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(definition))
    study_engine.launch(tmp_path / "s.yaml", name="tuned", storage_url=url_of(tmp_path))
    # the whole pool is refused, not only the seeds the 2 trials happened to draw from it
    drawn = {s for t in storage.load_study(storage.open_storage(url_of(tmp_path)), "tuned").trials
             for s in t.user_attrs["seeds"]}
    assert drawn <= {5, 6, 7, 8, 9}
    undrawn = min({5, 6, 7, 8, 9} - drawn)
    with pytest.raises(InputError, match=f"seed {undrawn} was a tuning seed of study:tuned"):
        sweep_engine.run(source="study:tuned", seeds=str(undrawn), name="z", test_cases=["steady-state"],
                   storage_url=url_of(tmp_path), root=tmp_path / "z", progress=False)
    argv = ["sweep", "run", "--config", "study:tuned#2", "--seeds", "0-5", "--name", "x", "--testcases",
            "steady-state", "--storage", url_of(tmp_path), "--root", str(tmp_path / "x")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "seed 5 was a tuning seed of study:tuned" in err
    assert not storage.study_exists(url_of(tmp_path), "x") and not (tmp_path / "x").exists()
    # fresh seeds: the 2 best configurations re-trained, each with its tuning score in status
    result = sweep_engine.run(source="study:tuned#2", seeds="100", name="y", test_cases=["steady-state"],
                        storage_url=url_of(tmp_path), root=tmp_path / "y", progress=False)
    assert [c["tuning_value"] is not None and "sec-ddpg" in c["test_median"] for c in result.configs] == [True, True]
    assert "tuning score" in result.text()


@pytest.mark.parametrize("args, message", [
    (["--seeds", "5-3"], "--seeds 5-3: the range is empty"),
    (["--seeds", "0-1", "--methods", "sac-ddpg"], "--methods = 'sac-ddpg' is not allowed"),
    (["--seeds", "0-1", "--config", "study:nope"], "no study named 'nope'"),
    (["--seeds", "0-1", "--config", "missing.yaml"], "no such file"),
    (["--seeds", "0-1", "--testcases", "steady"], "unknown grid test case 'steady'"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, message):
    before = sorted(os.listdir(tmp_path))
    argv = ["sweep", "run", "--name", "b", "--storage", url_of(tmp_path), "--root", str(tmp_path / "b"), *args]
    if "--config" not in args:
        argv += ["--config", str(run_file(tmp_path))]
        before = sorted(os.listdir(tmp_path))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(os.listdir(tmp_path)) == before


def test_seeds_overlapping_a_sweep_with_another_configuration_are_refused(reference, capsys):
    tmp_path, _ = reference
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"benchmark": "grid", "method": "sec-ddpg", "steps": 300,
                                     "config": {**TINY, "gamma": 0.9}}))
    argv = ["sweep", "run", "--config", str(other), "--methods", "sec-ddpg", "ddpg", "--seeds", "2-5", "--name", "ref",
            "--testcases", "steady-state", "--storage", url_of(tmp_path)]
    trials = len(storage.load_study(storage.open_storage(url_of(tmp_path)), "ref").get_trials())
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists with a different configuration" in err and "seeds 2, 3" in err
    assert len(storage.load_study(storage.open_storage(url_of(tmp_path)), "ref").get_trials()) == trials
