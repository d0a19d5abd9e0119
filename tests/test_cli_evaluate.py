"""`sec-hpo evaluate` for the baselines: output formats and bad input (one line, exit 2)."""
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from hpo.cli import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "hpo.cli", *args], capture_output=True, text=True)


def test_evaluate_json_and_trace(tmp_path, capsys):
    trace = tmp_path / "trace.csv"
    assert main(["evaluate", "--env", "grid", "--controller", "pi", "--testcase", "steady-state",
                 "--json", "--trace", str(trace)]) == 0
    result = json.loads(capsys.readouterr().out)[0]
    assert result["mean_reward"] == pytest.approx(-0.0276, abs=0.0005)
    frame = pd.read_csv(trace)
    assert len(frame) == 10_000
    # counters are integers and the time is step * ts, in seconds
    assert frame["step"].dtype == np.int64 and frame["episode"].dtype == np.int64
    np.testing.assert_array_equal(frame["step"], np.arange(1, 10_001))
    np.testing.assert_allclose(frame["time_s"], frame["step"] * 1e-4, rtol=1e-12)
    assert "1,0.0001," in trace.read_text().splitlines()[1]
    assert {"step", "reward_task", "v_d", "v_q", "v_0", "v_measured_d", "i_d", "r_load_ohm", "m_a"} <= set(frame.columns)
    # the trace is the run: its rewards give the same metric
    blocks = frame["reward_task"].to_numpy().reshape(20, 500)[:, 100:].mean(axis=1).mean()
    assert blocks == pytest.approx(result["mean_reward"])
    # control metrics over the same scored steps, from the true voltages [V] in the trace
    error = (frame[["v_ref_d", "v_ref_q", "v_ref_0"]].to_numpy()
             - frame[["v_d", "v_q", "v_0"]].to_numpy()).reshape(20, 500, 3)[:, 100:]
    assert result["rms_error"] == pytest.approx(np.sqrt(np.mean(error**2)))
    for j, axis in enumerate(["v_d", "v_q", "v_0"]):
        assert result[f"offset_{axis}"] == pytest.approx(np.abs(error[:, :, j].mean(axis=1)).mean())


def test_a_one_row_profile_holds_its_value_for_episode_steps(tmp_path, capsys):
    """One row used to be a one-step episode (same score for 0.01 and 1e300 Ohm); with
    episode_steps it is a constant load, and the score depends on it."""
    scores = {}
    for ohm in (0.01, 50.0, 1e300):
        profile = tmp_path / f"{ohm}.csv"
        profile.write_text(f"step,r_load_ohm\n0,{ohm}\n")
        assert main(["evaluate", "--load-profile", str(profile), "--option", "episode_steps=500", "--json"]) == 0
        scores[ohm] = json.loads(capsys.readouterr().out)[0]["mean_reward"]
    assert len(set(scores.values())) == 3
    constant = tmp_path / "constant.csv"
    pd.DataFrame({"step": range(500), "r_load_ohm": 50.0}).to_csv(constant, index=False)
    assert main(["evaluate", "--load-profile", str(constant), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["mean_reward"] == scores[50.0]


def test_user_load_profile_runs_like_validation(tmp_path, capsys):
    profile = tmp_path / "p.csv"
    pd.DataFrame({"step": range(2000), "r_load_ohm": [100.0] * 1000 + [20.0] * 1000}).to_csv(profile, index=False)
    assert main(["evaluate", "--load-profile", str(profile), "--json"]) == 0
    assert -0.06 < json.loads(capsys.readouterr().out)[0]["mean_reward"] < -0.02


@pytest.mark.parametrize("args, message", [
    (["--testcase", "nope"], "unknown grid test case 'nope'"),
    (["--load-profile", "/does/not/exist.csv"], "no such file"),
    (["--load-profile", "{tmp}/bad.csv"], "finite value >= 0.01 Ohm"),
    (["--load-profile", "{tmp}/short_circuit.csv"], "load resistance must be a finite value >= 0.01 Ohm (the plant's "
                                                    "closed form overflows below ~0.007 Ohm), got 1e-05"),
    (["--load-profile", "{tmp}/one_row.csv"], "1 row is a one-step episode, which scores the same for any load"),
    (["--trace", "/does/not/exist/trace.csv"], "directory /does/not/exist does not exist"),
    (["--trace", "{tmp}"], "is a directory; give a file name"),
    (["--trace", "{tmp}/bad.csv/trace.csv"], "bad.csv is not a directory"),
    (["--trace", "/proc/trace.csv"], "--trace: cannot write /proc/trace.csv"),
    (["--trace", "{tmp}/trace.txt"], "expected a .csv file"),
    (["--out", "{tmp}/table.json"], "expected a .csv or .md file"),
    (["--testcase", "hpo", "--testcase", "steady-state", "--trace", "{tmp}/t.csv"],
     "--trace: one controller and one test case per trace"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, args, message):
    (tmp_path / "bad.csv").write_text("step,r_load_ohm\n0,50\n1,-1\n")
    (tmp_path / "short_circuit.csv").write_text("step,r_load_ohm\n0,50\n1,1e-5\n")
    (tmp_path / "one_row.csv").write_text("step,r_load_ohm\n0,50\n")
    before = set(tmp_path.iterdir())
    proc = run_cli("evaluate", *[arg.format(tmp=tmp_path) for arg in args])
    assert proc.returncode == 2
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr
    assert set(tmp_path.iterdir()) == before                      # nothing written


@pytest.mark.parametrize("options, message", [
    (["episodes"], "--option 'episodes': expected NAME=VALUE"),
    (["episodez=2"], "--option episodez: no test case of this call takes it (hpo: episodes, episode_steps)"),
    (["episodes=0"], "grid test case 'hpo': episodes = 0 must be an integer in [1, 100000]"),
    (["episode_steps=-5"], "grid test case 'hpo': episode_steps = -5 must be an integer in [1, 100000000]"),
    (["episodes=2.5"], "episodes = 2.5 must be an integer in [1, 100000]"),
    (["episodes=two"], "episodes = 'two' must be an integer"),
    (["episodes=2", "episodes=3"], "--option episodes is given twice"),
])
def test_bad_test_case_options_give_one_line_and_exit_2(options, message):
    proc = run_cli("evaluate", "--testcase", "hpo", *[arg for option in options for arg in ("--option", option)])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_options_reach_the_test_case_as_a_study_passes_them(tmp_path, capsys):
    """--option NAME=VALUE builds the test case a study's objective.options builds; each test case
    of the call takes the options it knows (steady-state none, hpo episodes and episode_steps)."""
    from envs.grid.pi import GridCascadePI
    from envs.registry import get_test_case

    assert main(["evaluate", "--testcase", "hpo", "--testcase", "steady-state", "--option", "episodes=2",
                 "--option", "episode_steps=300", "--json"]) == 0
    hpo, steady = json.loads(capsys.readouterr().out)
    expected = get_test_case("grid", "hpo", episodes=2, episode_steps=300).run(GridCascadePI()).summary()
    assert {key: hpo[key] for key in expected} == expected
    assert steady["mean_reward"] == get_test_case("grid", "steady-state").run(GridCascadePI()).mean_reward

