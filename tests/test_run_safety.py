"""`train` and `evaluate --agent` on run directories a user can damage or craft, share or kill:
resume from the stored record, one writer, atomic writes, nothing unpickled, every error one line.
Tiny networks and a few hundred steps."""
import base64
import json
import os
import pickle
import shutil
import socket
import tempfile
import zipfile

import pandas as pd
import pytest
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.registry import get_test_case
from envs.wrappers import penalty_scale
from hpo.agents import build, runfile, schema
from hpo.agents.curve import EVAL_COLUMNS
from hpo.agents.rundir import read_run_record
from hpo.agents.training import train
from hpo.cli.main import main

from helpers import one_error_line

pytestmark = pytest.mark.slow

TINY = {"actor_layers": 1, "actor_neurons": 16, "critic_layers": 1, "critic_neurons": 16,
        "episode_steps": 200, "batch_size": 32}


def tiny_spec(steps=400, **config):
    return schema.RunSpec("grid", "sec-ddpg", "ddpg", steps, dict(TINY, **config))


def run_file(tmp_path, steps=400, **extra):
    path = tmp_path / "tiny.yaml"
    path.write_text(f"benchmark: grid\nmethod: sec-ddpg\nsteps: {steps}\n"
                    + "".join(f"{k}: {v}\n" for k, v in extra.items())
                    + "config:\n" + "".join(f"  {k}: {v}\n" for k, v in TINY.items()))
    return path


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished 400-step run from a run file with a --set on top, seed 2."""
    tmp = tmp_path_factory.mktemp("finished")
    out = tmp / "run"
    assert main(["train", "--config", str(run_file(tmp)), "--seed", "2", "--set", "tau=0.01", "--out", str(out),
                 "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A 600-step run killed after its checkpoint at step 200."""
    out = tmp_path_factory.mktemp("killed") / "run"

    def kill(model, step):
        if step >= 300:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(tiny_spec(600), seed=0, out_dir=out, progress=False, checkpoint_every=200, eval_callback=kill,
              eval_every=100)
    assert (out / "checkpoint" / "state.json").is_file()
    return out


def copy(run, tmp_path):
    shutil.copytree(run, tmp_path / "copy")
    return tmp_path / "copy"


# --- item 1: --resume reads the run's configuration ------------------------------------------

def test_resume_reads_the_stored_configuration_and_refuses_contradicting_flags(finished_run, tmp_path, capsys):
    run = copy(finished_run, tmp_path)
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 0
    assert "seed 2 for 400 steps" in capsys.readouterr().out
    # flags that agree with the record are fine
    assert main(["train", "--out", str(run), "--resume", "--seed", "2", "--steps", "400", "--set", "tau=0.01",
                 "--no-progress"]) == 0
    capsys.readouterr()
    for flags, message in [(["--steps", "500"], "was started with steps=400, not 500; drop --steps"),
                           (["--seed", "0"], "was started with seed=2, not 0; drop --seed"),
                           (["--method", "ddpg"], "was started with method='sec-ddpg', not 'ddpg'"),
                           (["--set", "tau=0.02"], "was started with a different tau=0.01")]:
        assert main(["train", "--out", str(run), "--resume", "--no-progress", *flags]) == 2
        assert message in one_error_line(capsys)


# --- item 2: a budget shorter than one episode -----------------------------------------------

def test_a_budget_shorter_than_one_episode_warns_and_records_the_unfinished_episode(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(["train", "--config", str(run_file(tmp_path, steps=150)), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines() == [
        "sec-hpo: warning: steps = 150 is shorter than one episode (episode_steps = 200); "
        "the curve will hold one unfinished episode"]
    assert "nan" not in captured.out and "unfinished episode (150 steps)" in captured.out
    curve = pd.read_csv(out / "curve.csv")
    assert list(curve["length"]) == [150] and list(curve["partial"]) == [True]
    assert curve["reward_task"].notna().all()


# --- item 3: periodic evaluation, losses, learning rate, kappas, TensorBoard --------------------

def test_periodic_evaluation_and_the_curve_columns(tmp_path):
    case = get_test_case("grid", "hpo", episodes=1, episode_steps=100)
    spec = tiny_spec(600, learning_rate=1e-3, final_learning_rate=1e-4, lr_decay_start=0.0, lr_decay_end=1.0)
    result = train(spec, seed=0, out_dir=tmp_path / "run", progress=False, eval_every=200, eval_test_case=case,
                   tensorboard_dir=tmp_path / "tb")
    evaluations = pd.read_csv(tmp_path / "run" / "eval.csv")
    assert list(evaluations.columns) == list(EVAL_COLUMNS) and list(evaluations["step"]) == [200, 400]
    assert evaluations[["mean_reward", "mean_reward_noise_free", "rms_error", "wall_s"]].notna().all().all()
    assert (evaluations["rms_error"] > 0).all() and (evaluations["mean_reward"] < 0).all()
    curve = result.curve
    assert curve[["actor_loss", "critic_loss"]].notna().all().all()       # updates start at step 100
    # the rate of the actor's last update, at most train_freq = 2 steps before the row's step
    schedule = build.learning_rate_schedule(spec.config)
    for step, rate in zip(curve["step"], curve["learning_rate"]):
        assert schedule.at_fraction(step / 600) <= rate <= schedule.at_fraction((step - 2) / 600)
    c = spec.config
    assert list(curve["kappa_p"]) == [penalty_scale(c["penalty_p"], c["penalty_p_decay_start"], 600, k)
                                      for k in curve["step"]]
    assert curve["wall_s"].is_monotonic_increasing
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())


def test_a_killed_run_with_evaluations_resumes_to_the_same_eval_csv(tmp_path):
    case = get_test_case("grid", "hpo", episodes=1, episode_steps=50)

    def kill(model, step):
        if step >= 400:
            raise KeyboardInterrupt

    options = dict(seed=0, progress=False, checkpoint_every=300, eval_every=100, eval_test_case=case)
    train(tiny_spec(600), out_dir=tmp_path / "whole", **options)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_spec(600), out_dir=tmp_path / "killed", eval_callback=kill, **options)
    train(tiny_spec(600), out_dir=tmp_path / "killed", resume=True, **options)
    whole, resumed = (pd.read_csv(tmp_path / name / "eval.csv").drop(columns="wall_s") for name in ("whole", "killed"))
    assert list(whole["step"]) == [100, 200, 300, 400, 500]
    pd.testing.assert_frame_equal(resumed, whole)


# --- item 4: the run file's seed ---------------------------------------------------------------

def test_a_run_file_seed_is_the_default_and_seed_overrides_it(tmp_path):
    path = run_file(tmp_path, steps=150, seed=5)
    assert runfile.load_run_file(path)[1] == 5
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    assert read_run_record(tmp_path / "a").seed == 5
    assert main(["train", "--config", str(path), "--seed", "6", "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert read_run_record(tmp_path / "b").seed == 6
    bad = run_file(tmp_path, seed=-3)
    with pytest.raises(schema.InputError, match=r"tiny.yaml: seed = -3 must be an integer in \[0, 4294967295\]"):
        runfile.load_run_file(bad)


# --- item 6: no SB3 temp folder, no progress bar off a terminal --------------------------------

def test_training_leaves_no_sb3_folder_and_draws_no_bar_off_a_terminal(tmp_path, monkeypatch, capsys):
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    assert main(["train", "--config", str(run_file(tmp_path, steps=150)), "--out", str(tmp_path / "r")]) == 0
    assert list(temp.iterdir()) == []
    assert "\r" not in capsys.readouterr().err          # stderr is captured here, not a terminal


# --- item 9: nothing in a run directory is unpickled ---------------------------------------------

class WritesMarker:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def test_a_crafted_model_zip_does_not_run_code(finished_run, tmp_path, capsys):
    run, marker = copy(finished_run, tmp_path), tmp_path / "pwned"
    model = run / "model.zip"
    with zipfile.ZipFile(model) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    payload = base64.b64encode(pickle.dumps(WritesMarker(marker))).decode()
    for key in ("observation_space", "action_space", "lr_schedule", "action_noise"):
        data[key] = {":type:": "<class 'object'>", ":serialized:": payload}
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(model, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    capsys.readouterr()
    assert main(["evaluate", "--agent", str(run), "--testcase", "steady-state", "--json"]) == 0
    assert not marker.exists()
    assert json.loads(capsys.readouterr().out)[0]["mean_reward"] < 0


def test_a_pickled_checkpoint_is_refused_without_loading_it(killed_run, tmp_path, capsys):
    run, marker = copy(killed_run, tmp_path), tmp_path / "pwned"
    (run / "checkpoint" / "state.pkl").write_bytes(pickle.dumps(WritesMarker(marker)))
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 2
    assert "a pickled checkpoint of an earlier version is not loaded" in one_error_line(capsys)
    assert not marker.exists()
    assert {p.name for p in (run / "checkpoint").iterdir()} == {
        "weights.pt", "replay_buffer.npz", "arrays.npz", "state.json", "state.pkl"}


# --- item 10: one writer per run directory ------------------------------------------------------

def test_a_second_train_on_a_running_directory_exits_2_naming_the_holder(tmp_path, capsys):
    second = []

    def start_another(model, step):
        second.append(main(["train", "--out", str(tmp_path / "run"), "--resume", "--no-progress"]))
        second.append(capsys.readouterr().err)

    train(tiny_spec(300), seed=0, out_dir=tmp_path / "run", progress=False, eval_callback=start_another,
          eval_every=200)
    code, err = second
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"is in use by another training run (pid {os.getpid()} on {socket.gethostname()})" in err
    # the lock goes with the process: the finished run can be resumed (returned) now
    assert main(["train", "--out", str(tmp_path / "run"), "--resume", "--no-progress"]) == 0


# --- item 12: atomic final writes; evaluate on an unfinished run --------------------------------

def test_a_kill_during_the_model_write_leaves_no_torn_model(tmp_path, monkeypatch, capsys):
    def torn_save(self, path, *args, **kwargs):
        with open(path, "wb") as f:
            f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(OffPolicyAlgorithm, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_spec(150), seed=0, out_dir=tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "model.zip").exists()
    assert [p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".")] == []
    assert main(["evaluate", "--agent", str(tmp_path / "run")]) == 2
    assert "the run has not finished (no checkpoint yet); continue it with" in one_error_line(capsys)


def test_evaluate_on_a_killed_run_says_it_is_unfinished(killed_run, capsys):
    assert main(["evaluate", "--agent", str(killed_run)]) == 2
    assert one_error_line(capsys).endswith(f"{killed_run}: the run has not finished (200 steps done); "
                                           f"continue it with `sec-hpo train --out {killed_run} --resume`")


# --- item 14: damaged run directories give one line and exit 2 -----------------------------------

def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize("damage, message", [
    (lambda run: truncate(run / "checkpoint" / "state.json"), "damaged checkpoint (JSONDecodeError"),
    (lambda run: (run / "checkpoint" / "weights.pt").write_bytes(b""), "damaged checkpoint"),
    (lambda run: truncate(run / "checkpoint" / "replay_buffer.npz"), "damaged checkpoint"),
    (lambda run: truncate(run / "checkpoint" / "arrays.npz"), "damaged checkpoint"),
    (lambda run: (run / "status.json").write_text("{"), "status.json: not valid JSON"),
    (lambda run: (run / "status.json").write_text('{"finished": "yes"}'), "status.json: not a run status"),
    (lambda run: (run / "config.json").write_text("[]"), "config.json: a run record is a JSON object"),
])
def test_resume_of_a_damaged_run_gives_one_line(killed_run, tmp_path, capsys, damage, message):
    run = copy(killed_run, tmp_path)
    damage(run)
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 2
    assert message in one_error_line(capsys)


def edit_record(run, **changes):
    data = json.loads((run / "config.json").read_text())
    for key, value in changes.items():
        if key in data:
            data[key] = value
        else:
            data["config"][key] = value
    (run / "config.json").write_text(json.dumps(data))


@pytest.mark.parametrize("damage, message", [
    (lambda run: (run / "model.zip").write_bytes(b"garbage"), "model.zip: not a model of this run's configuration"),
    (lambda run: (run / "model.zip").write_bytes(b""), "model.zip: not a model of this run's configuration"),
    (lambda run: edit_record(run, past_measurements=3), "model.zip: not a model of this run's configuration"),
    (lambda run: edit_record(run, algo="ppo"), "algo = 'ppo' is not allowed"),
    (lambda run: (run / "config.json").write_text("{"), "config.json: not valid JSON"),
    (lambda run: (run / "status.json").unlink(), "the run has not finished (no checkpoint yet)"),
])
def test_evaluate_of_a_broken_run_gives_one_line(finished_run, tmp_path, capsys, damage, message):
    run = copy(finished_run, tmp_path)
    damage(run)
    assert main(["evaluate", "--agent", str(run)]) == 2
    assert message in one_error_line(capsys)


@pytest.mark.parametrize("below", ["", "run"])
def test_train_out_on_a_file_gives_one_line_and_writes_nothing(tmp_path, capsys, below):
    config = run_file(tmp_path)
    (tmp_path / "file").write_text("")
    before = sorted(tmp_path.rglob("*"))
    assert main(["train", "--config", str(config), "--out", str(tmp_path / "file" / below), "--no-progress"]) == 2
    assert "is not a directory" in one_error_line(capsys)
    assert sorted(tmp_path.rglob("*")) == before


def test_train_out_on_a_read_only_location_gives_one_line(tmp_path, capsys):
    # sysfs takes no new files, not even from root (who writes into a chmod 500 directory)
    assert main(["train", "--config", str(run_file(tmp_path)), "--out", "/sys/sec-hpo-run", "--no-progress"]) == 2
    line = one_error_line(capsys)
    assert line.startswith("sec-hpo: error: --out /sys/sec-hpo-run: ")
    assert "not writable" in line or "cannot write there" in line
