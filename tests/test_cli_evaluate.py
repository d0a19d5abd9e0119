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
    result = json.loads(capsys.readouterr().out)
    assert result["mean_reward"] == pytest.approx(-0.0276, abs=0.0005)
    frame = pd.read_csv(trace)
    assert len(frame) == 10_000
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


def test_user_load_profile_runs_like_validation(tmp_path, capsys):
    profile = tmp_path / "p.csv"
    pd.DataFrame({"step": range(2000), "r_load_ohm": [100.0] * 1000 + [20.0] * 1000}).to_csv(profile, index=False)
    assert main(["evaluate", "--load-profile", str(profile), "--json"]) == 0
    assert -0.06 < json.loads(capsys.readouterr().out)["mean_reward"] < -0.02


@pytest.mark.parametrize("args, message", [
    (["--testcase", "nope"], "unknown grid test case 'nope'"),
    (["--load-profile", "/does/not/exist.csv"], "no such file"),
    (["--load-profile", "BAD"], "finite value > 0"),
    (["--trace", "/does/not/exist/trace.csv"], "does not exist"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, args, message):
    if args[-1] == "BAD":
        bad = tmp_path / "bad.csv"
        bad.write_text("step,r_load_ohm\n0,50\n1,-1\n")
        args = [args[0], str(bad)]
    proc = run_cli("evaluate", *args)
    assert proc.returncode == 2
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr
