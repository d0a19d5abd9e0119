"""What several test modules share, written once: paths, storage URLs, running the CLI in a
subprocess, reading a sweep's cells back, killing and freezing workers, the tiny PI study, and
the float32 tolerance of the batched engine."""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import optuna
import yaml
from optuna.trial import TrialState

from envs.errors import InputError
from hpo.execution import storage

REPO = Path(__file__).resolve().parents[1]
# float32 round-off between the batched engine and SB3 (the same algorithm, other kernels)
FLOAT32 = dict(atol=1e-6, rtol=1e-5)
PI_SEARCH = {
    "voltage_kp": {"low": 0.0, "high": 0.5},
    "voltage_ki": {"low": 1.0, "high": 2000.0, "log": True},
    "current_kp": {"low": 1e-3, "high": 0.3, "log": True},
    "current_ki": {"low": 0.1, "high": 1000.0, "log": True},
}
CHROMIUM = Path("/usr/bin/chromium")
TRIAL_FIELDS = ("number", "state", "values", "params", "distributions", "intermediate_values", "user_attrs",
                "system_attrs", "datetime_start", "datetime_complete")


def url_of(tmp_path: Path, file: str = "studies.db") -> str:
    return f"sqlite:///{tmp_path / file}"


def command(tmp_path: Path, *args: str) -> subprocess.Popen:
    """`sec-hpo ARGS` started in its own session in `tmp_path` (so a test can kill the whole group)."""
    return subprocess.Popen([sys.executable, "-m", "hpo.cli", *args], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                            start_new_session=True)


def sweep_command(tmp_path: Path, *args: str) -> subprocess.Popen:
    """`sec-hpo sweep ARGS --storage <tmp_path's database>` started as `command` starts it."""
    return command(tmp_path, "sweep", *args, "--storage", url_of(tmp_path))


def run_cli(*args: str, **options) -> subprocess.CompletedProcess:
    """`sec-hpo ARGS` run to its end, output captured."""
    return subprocess.run([sys.executable, "-m", "hpo.cli", *args], capture_output=True, text=True, **options)


def one_error_line(capsys) -> str:
    """The one `sec-hpo: error:` line the command printed, and nothing else on stderr."""
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sec-hpo: error: "), err
    return err.strip()


def trials_per_cell(url: str, name: str) -> dict[str, list]:
    """Per cell key of sweep `name`, its trials (attempts) in order."""
    cells: dict[str, list] = {}
    for t in storage.load_study(storage.open_storage(url, read_only=True), name).get_trials():
        if "cell" in t.user_attrs:
            cells.setdefault(t.user_attrs["cell"]["key"], []).append(t)
    return cells


def kill_9_and_list_finished(launcher: subprocess.Popen, url: str, name: str) -> dict[str, int]:
    """Kill the sweep command `launcher` (its whole session) with SIGKILL; then per finished cell
    of sweep `name`, the number of its COMPLETE trial."""
    os.killpg(launcher.pid, signal.SIGKILL)
    launcher.communicate(timeout=30)
    return {key: trials[-1].number for key, trials in trials_per_cell(url, name).items()
            if trials[-1].state == TrialState.COMPLETE}


# a sweep of tiny agents: 300 steps per cell, a few seconds each
TINY_SWEEP_CONFIG = {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16,
                     "batch_size": 16, "train_freq": 50, "episode_steps": 150, "learning_starts": 50}

# a search of learning_rate alone must fix the final rate at most the search's floor (1e-6); with
# the default final rate (3.13e-4) half the sampled trials would be invalid, and are refused
LR_FLOOR = {"final_learning_rate": 1e-6}


def sweep_run_file(tmp_path: Path, **config) -> Path:
    """A run file of tiny SEC-DDPG grid agents (TINY_SWEEP_CONFIG, `config` on top), 300 steps."""
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump({"benchmark": "grid", "method": "sec-ddpg", "steps": 300,
                                    "config": {**TINY_SWEEP_CONFIG, **config}}))
    return path


def per_seed(url: str, name: str) -> dict:
    """Per (method, seed) of a finished sweep, its steady-state metrics."""
    from hpo.sweeps import results

    cells = results.results(name, storage_url=url).cells
    assert (cells["state"] == "done").all(), cells[["method", "seed", "state", "error"]].to_string()
    columns = [c for c in cells.columns if c.startswith("steady-state:")]
    return {(row["method"], row["seed"]): tuple(row[c] for c in columns) for _, row in cells.iterrows()}


def running_trials(url: str, name: str) -> list[optuna.trial.FrozenTrial]:
    """The RUNNING trials of a study that another process is creating and running (none yet: [])."""
    try:
        # read-only: a worker the test froze (SIGSTOP) inside a write transaction holds the write
        # lock, which a writable connection's BEGIN IMMEDIATE would wait on until it gives up
        study = storage.load_study(storage.open_storage(url, read_only=True), name)
    except InputError:
        return []
    return study.get_trials(states=(TrialState.RUNNING,))


def pi_study(path: Path, *, trials=6, workers=2, episodes=2, episode_steps=200, **extra) -> Path:
    """A small grid PI study definition at `path` (a trial costs a fraction of a second)."""
    definition = {"benchmark": "grid", "method": "pi", "trials": trials, "workers": workers,
                  "search": PI_SEARCH, "sampler": {"name": "tpe", "startup_trials": 3},
                  "objective": {"options": {"episodes": episodes, "episode_steps": episode_steps}},
                  "lease": {"heartbeat_s": 1, "grace_s": 5}, **extra}
    path.write_text(yaml.safe_dump(definition))
    return path


def freeze_a_running_trial(running: Callable[[], list], launcher: subprocess.Popen):
    """A RUNNING trial whose objective has drawn all its gains (one killed before that has fewer to
    keep), with its worker frozen (SIGSTOP) and checked to still hold it: a trial that finished
    between the poll and the signal would not be a killed trial."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        time.sleep(0.1)
        candidates = [t for t in running() if "pid" in t.user_attrs and len(t.params) == len(PI_SEARCH)]
        if not candidates:
            continue
        pid = candidates[0].user_attrs["pid"]
        os.kill(pid, signal.SIGSTOP)
        still = [t for t in running() if t.number == candidates[0].number]
        if still:
            return still[0]
        os.kill(pid, signal.SIGCONT)
    launcher.kill()
    raise AssertionError(f"no trial started: {launcher.communicate()}")


def assert_same_trials(copy: list, original: list) -> None:
    assert len(copy) == len(original)
    for a, b in zip(copy, original):
        for field in TRIAL_FIELDS:
            assert getattr(a, field) == getattr(b, field), (b.number, field)


# --- headless Chromium (Debian's package) for the report page ------------------------------------

IMAGE_CHECK = """<script>
window.addEventListener('load', function () {
  var images = Array.from(document.images);
  var broken = images.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  var marker = document.createElement('pre');
  marker.id = 'image-check';
  marker.textContent = JSON.stringify({images: images.length,
                                       broken: broken.map(function (i) { return i.getAttribute('src'); })});
  document.body.appendChild(marker);
});
</script>"""


def install_chromium() -> str | None:
    """None once /usr/bin/chromium exists, else why it could not be installed. One test process
    at a time (pytest-xdist runs several; two apt-gets at once fail on dpkg's lock)."""
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        return "/usr/bin/chromium missing; install Debian's package as root: apt-get install -y chromium"
    with open(Path(tempfile.gettempdir()) / "sec-hpo-tests-chromium.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return None if CHROMIUM.exists() else _apt_install_chromium()


def _apt_install_chromium() -> str | None:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for command in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium"]):
        try:
            done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=1200)
        except subprocess.TimeoutExpired:
            return f"`{' '.join(command)}` did not finish in 20 minutes"
        if done.returncode:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            return f"`{' '.join(command)}` failed: {last}"
    return None if CHROMIUM.exists() else "apt-get installed chromium but /usr/bin/chromium is absent"


def open_in_chromium(chromium: Path, index: Path, work: Path) -> tuple[dict, list[str]]:
    """(image check result, URLs the page asked the network stack for) of `index` in a fresh profile.
    Every host name resolves to nothing, so even a request the page made would not leave."""
    harness = index.with_name("browser_check.html")
    harness.write_text(index.read_text().replace("</body>", IMAGE_CHECK + "</body>"))
    netlog = work / "netlog.json"
    command = [str(chromium), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={work / 'profile'}", "--host-resolver-rules=MAP * ~NOTFOUND",
               f"--log-net-log={netlog}", "--virtual-time-budget=10000", "--dump-dom", harness.as_uri()]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    marker = done.stdout.split('<pre id="image-check">', 1)[1].split("</pre>", 1)[0]
    log = json.loads(netlog.read_text())
    start_job = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    # the page's own requests are keyed by its file:// site; Chromium's background services
    # (update checks) are not, and the resolver rule stops those anyway
    from_page = [e["params"]["url"] for e in log["events"] if e["type"] == start_job
                 and e.get("params", {}).get("network_isolation_key", "").startswith("file://")]
    return json.loads(marker), from_page
