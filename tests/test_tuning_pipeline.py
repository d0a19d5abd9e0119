"""`sec-hpo paper` with a tuning stage: one study per method tuned to its budget, each study's best
trials re-validated on fresh seeds, the report comparing them; killed mid-study and resumed, it
ends with the report an uninterrupted run writes."""
import os
import signal
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml
from optuna.trial import TrialState

from hpo.execution import storage

from helpers import LR_FLOOR, command

TINY_NETS = {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16, "batch_size": 16,
             "train_freq": 50, "episode_steps": 150, "learning_starts": 50}


def study_file(folder: Path, method: str) -> str:
    search = ["learning_rate", "gamma", "tau", *(["integrator_gain"] if method == "sec-ddpg" else [])]
    definition = {"benchmark": "grid", "method": method, "algo": "ddpg", "engine": "batched", "budget_steps": 300,
                  "trials": 2, "workers": 1, "seed": 3, "search": search, "fixed": {**TINY_NETS, **LR_FLOOR},
                  "sampler": {"name": "tpe", "startup_trials": 1},
                  "objective": {"test_case": "hpo", "options": {"episodes": 1, "episode_steps": 200},
                                "seeds_per_trial": 2, "aggregate": "median"},
                  "lease": {"heartbeat_s": 1, "grace_s": 5}}
    path = folder / f"tiny_{method}.yaml"
    path.write_text(yaml.safe_dump(definition))
    return path.name


def scale_file(folder: Path) -> Path:
    scale = {"description": "a tiny tuned comparison", "workers": 1,
             "benchmarks": {"grid": {"tune": {"studies": [study_file(folder, "sec-ddpg"), study_file(folder, "ddpg")],
                                              "top": 1},
                                     "seeds": "100-101", "test_cases": ["steady-state"]}}}
    path = folder / "tiny.yaml"
    path.write_text(yaml.safe_dump(scale))
    return path


def run_paper(folder: Path, out: str):
    return command(folder, "paper", "--scale", "tiny.yaml", "--benchmark", "grid", "--out", out, "--no-progress")


def tables(out: Path) -> dict[str, pd.DataFrame]:
    return {path.relative_to(out).as_posix(): pd.read_csv(path) for path in sorted((out / "grid").rglob("*.csv"))}


def study_trials(url: str, name: str) -> list[tuple]:
    study = storage.load_study(storage.open_storage(url), name)
    return [(t.params, t.values, t.user_attrs["seeds"]) for t in study.get_trials() if t.state == TrialState.COMPLETE]


@pytest.mark.slow
def test_the_tuning_stage_killed_mid_study_and_resumed_ends_with_the_uninterrupted_report(tmp_path):
    scale_file(tmp_path)
    whole = run_paper(tmp_path, "whole")
    out, err = whole.communicate(timeout=900)
    assert whole.returncode == 0, out[-2000:] + err[-2000:]
    assert "tuning 1/2: study paper-tiny-grid-sec-ddpg" in out and "tuning 2/2: study paper-tiny-grid-ddpg" in out
    # the card counts both tuning studies (the sweep's source joins them with "+")
    card = (tmp_path / "whole" / "grid" / "card.md").read_text()
    assert "| study paper-tiny-grid-sec-ddpg |" in card and "| study paper-tiny-grid-ddpg |" in card

    killed = run_paper(tmp_path, "again")
    url, name = f"sqlite:///{tmp_path / 'again' / 'sec_hpo.db'}", "paper-tiny-grid-sec-ddpg"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:      # mid-study: one trial finished, the next one running
        time.sleep(0.2)
        if (tmp_path / "again" / "sec_hpo.db").exists() and storage.study_exists(url, name):
            trials = storage.load_study(storage.open_storage(url, read_only=True), name).get_trials()
            # the running trial has drawn all its parameters: one killed before keeps only those it
            # drew, and its retry draws the rest again (not what the uninterrupted run drew)
            if any(t.state == TrialState.COMPLETE for t in trials) and any(
                    t.state == TrialState.RUNNING and len(t.params) == 4 for t in trials):
                break
    else:
        pytest.fail("the study never had a finished and a running trial")
    os.killpg(killed.pid, signal.SIGKILL)
    killed.communicate(timeout=60)
    resumed = run_paper(tmp_path, "again")
    out, err = resumed.communicate(timeout=900)
    assert resumed.returncode == 0, out[-2000:] + err[-2000:]

    whole_url = f"sqlite:///{tmp_path / 'whole' / 'sec_hpo.db'}"
    for method in ("sec-ddpg", "ddpg"):
        study = f"paper-tiny-grid-{method}"
        assert study_trials(url, study) == study_trials(whole_url, study)
    expected, actual = tables(tmp_path / "whole"), tables(tmp_path / "again")
    assert expected.keys() == actual.keys() and "grid/tables/sec_vs_ddpg.csv" in expected
    for key in expected:
        pd.testing.assert_frame_equal(actual[key], expected[key], obj=key)
