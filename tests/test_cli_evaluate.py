"""`sec-hpo evaluate` for the baselines: output formats and bad input (one line, exit 2)."""
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from hpo.cli.main import main

from helpers import run_cli


@pytest.mark.slow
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
    assert {"step", "reward_task", "v_d", "v_q", "v_0", "v_measured_d", "i_d", "r_load_ohm",
            "m_a"} <= set(frame.columns)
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
@pytest.mark.slow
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
@pytest.mark.slow
def test_bad_test_case_options_give_one_line_and_exit_2(options, message):
    proc = run_cli("evaluate", "--testcase", "hpo", *[arg for option in options for arg in ("--option", option)])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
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



@pytest.mark.slow
def test_trace_is_streamed_to_disk_and_equals_the_in_memory_trace(tmp_path):
    """--trace writes rows in chunks as the run goes (bounded memory on a 10-million-step profile);
    the file is the in-memory trace's CSV."""
    from envs.grid.pi import GridCascadePI
    from envs.registry import get_test_case
    from envs.testcases import TraceCsv

    case = get_test_case("grid", "hpo", episodes=2, episode_steps=1500)
    pi, lines_seen = GridCascadePI(), []
    path = tmp_path / "trace.csv"

    def watching_pi(obs):
        lines_seen.append(path.read_text().count("\n") if path.exists() else 0)
        return pi(obs)
    watching_pi.reset = pi.reset
    with open(path, "w", newline="") as file:
        streamed = case.run(watching_pi, trace=TraceCsv(file, chunk_rows=500))
    in_memory = case.run(GridCascadePI(), trace=True)
    assert streamed.trace is None and streamed.summary() == in_memory.summary()
    assert path.read_text() == in_memory.trace.to_csv(index=False)
    # during the run the file grew chunk by chunk: header + 500 rows after 500 steps, and so on
    assert sorted(set(lines_seen)) == [0] + [1 + 500 * k for k in range(1, 6)]


@pytest.mark.slow
def test_progress_bar_only_on_a_terminal(tmp_path):
    import fcntl
    import os
    import pty
    import struct
    import termios

    args = [sys.executable, "-m", "hpo.cli", "evaluate", "--testcase", "hpo", "--option", "episodes=2",
            "--option", "episode_steps=2000"]
    piped = subprocess.run(args, capture_output=True, text=True)
    assert piped.returncode == 0 and piped.stderr == ""            # no progress bar in logs
    main_fd, terminal_fd = pty.openpty()
    # a real terminal's size (a fresh pty is 0 x 0, where tqdm hides every bar)
    fcntl.ioctl(terminal_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=terminal_fd)
    os.close(terminal_fd)
    output = b""
    while True:
        try:
            chunk = os.read(main_fd, 4096)
        except OSError:
            break
        if not chunk:
            break
        output += chunk
    assert proc.wait() == 0
    os.close(main_fd)
    assert b"grid hpo" in output and b"4000/4000" in output


TINY_AGENT = {"actor_layers": 1, "actor_neurons": 16, "critic_layers": 1, "critic_neurons": 16,
              "episode_steps": 100, "batch_size": 16, "learning_starts": 50}


@pytest.fixture(scope="module")
def agent_dirs(tmp_path_factory):
    from hpo.agents import schema
    from hpo.agents.training import train

    root = tmp_path_factory.mktemp("agents")
    dirs = {}
    for benchmark, method in [("grid", "sec-ddpg"), ("grid", "ddpg"), ("drive", "ddpg")]:
        spec = schema.RunSpec(benchmark, method, "ddpg", 200, dict(TINY_AGENT))
        dirs[benchmark, method] = train(spec, seed=1, out_dir=root / f"{benchmark}-{method}", progress=False).out_dir
    return dirs


@pytest.mark.slow
def test_several_agents_and_the_pi_in_one_table(agent_dirs, tmp_path, capsys):
    from envs.registry import get_benchmark
    from hpo.agents.evaluation import evaluate_agent

    sec, ddpg = agent_dirs["grid", "sec-ddpg"], agent_dirs["grid", "ddpg"]
    profile = tmp_path / "profile.csv"
    pd.DataFrame({"step": range(300), "r_load_ohm": [100.0] * 150 + [20.0] * 150}).to_csv(profile, index=False)
    options = ["--option", "episodes=2", "--option", "episode_steps=200"]     # the profile takes episode_steps
    out = tmp_path / "table.csv"
    assert main(["evaluate", "--agent", str(sec), "--agent", str(ddpg), "--controller", "pi", "--testcase", "hpo",
                 "--load-profile", str(profile), *options, "--json", "--out", str(out)]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(row["controller"], row["test_case"]) for row in rows] == [
        (f"sec-ddpg {sec}", "hpo"), (f"sec-ddpg {sec}", "profile"),
        (f"ddpg {ddpg}", "hpo"), (f"ddpg {ddpg}", "profile"), ("pi", "hpo"), ("pi", "profile")]
    grid = get_benchmark("grid")
    hpo_case = grid.test_case("hpo", episodes=2, episode_steps=200)
    profile_case = grid.test_case("profile", path=str(profile), episode_steps=200)
    assert rows[0]["mean_reward"] == evaluate_agent(sec, hpo_case).mean_reward
    assert rows[3]["mean_reward"] == evaluate_agent(ddpg, profile_case).mean_reward
    assert rows[4]["mean_reward"] == hpo_case.run(grid.baseline()).mean_reward
    pd.testing.assert_frame_equal(pd.read_csv(out), pd.DataFrame(rows))
    # the Markdown table: one row per controller and test case
    assert main(["evaluate", "--agent", str(sec), "--agent", str(ddpg), "--testcase", "hpo", *options]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[0].startswith("| controller") and "nan" not in "".join(lines)


@pytest.mark.slow
def test_agents_of_two_benchmarks_are_refused(agent_dirs, tmp_path, capsys):
    grid, drive = agent_dirs["grid", "ddpg"], agent_dirs["drive", "ddpg"]
    out = tmp_path / "table.md"
    for args, message in [
        (["--agent", str(grid), "--agent", str(drive)], f"--agent {drive}: a drive agent; this call evaluates grid"),
        (["--benchmark", "drive", "--agent", str(grid)], f"--agent {grid}: a grid agent; this call evaluates drive"),
    ]:
        assert main(["evaluate", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
