"""What `pip install .` (not only an editable install) puts into the package, and that an installed
wheel runs the paper pipeline from outside the repository (its experiments are package data)."""
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import venv

import pytest
import tomllib

from helpers import REPO

ROOT = REPO


def test_every_package_directory_is_listed_in_pyproject():
    # setuptools installs only the packages pyproject lists: a subpackage left out works in the
    # editable install of `make test` and is missing from a wheel (hpo.studies once was)
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(init.parent.relative_to(ROOT).parts)
             for top in ("envs", "hpo", "reports", "studies") for init in (ROOT / top).rglob("__init__.py")}
    assert found <= listed
    # the rest are data-only folders (YAML, CSV), listed so that setuptools ships them without the
    # "absent from the packages configuration" warning; each holds package data and no code
    data_only = listed - found
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for name in data_only:
        folder = ROOT.joinpath(*name.split("."))
        assert folder.is_dir() and not list(folder.glob("*.py")), name
        assert any(list(folder.glob(pattern)) for pattern in package_data[name]), name


TINY_SCALE = """description: one tiny grid sweep, from the installed package's run file
workers: 1
benchmarks:
  grid:
    config: runs/tiny_grid_sec.yaml
    methods: [sec-ddpg, ddpg]
    seeds: 100-100
    steps: 300
    test_cases: [steady-state]
"""


@pytest.mark.slow
def test_a_wheel_installed_into_a_fresh_venv_runs_the_paper_pipeline_outside_the_repository(tmp_path):
    # built from a copy: setuptools writes build/ and *.egg-info beside the sources it builds
    source = tmp_path / "source"
    outputs = {".git", ".venv", "build", "results", "runs", ".pytest_cache"}     # the checkout's, not package data

    def ignore(folder: str, names: list[str]) -> set[str]:
        top = {name for name in names if name in outputs} if folder == str(ROOT) else set()
        return top | {name for name in names if name == "__pycache__" or name.endswith(".egg-info")}

    shutil.copytree(ROOT, source, ignore=ignore)
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(wheels), str(source)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-2000:]
    [wheel] = wheels.glob("sec_hpo-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    # the dependencies (torch, SB3, ...) come from this test's environment, by path: the fresh venv
    # gets the package itself from the wheel only (no editable finder, no source tree on the path)
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    with open(os.path.join(site, "dependencies.pth"), "w") as pth:
        pth.write(sysconfig.get_paths()["purelib"] + "\n")
    installed = subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "-q", str(wheel)],
                               capture_output=True, text=True, timeout=600)
    assert installed.returncode == 0, installed.stderr[-2000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "tiny.yaml").write_text(TINY_SCALE)
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    where = subprocess.run([str(python), "-c", "import hpo, studies; print(hpo.__file__, studies.__file__)"],
                           capture_output=True, text=True, cwd=work, env=env, check=True).stdout
    assert str(ROOT) not in where and "site-packages" in where, where
    done = subprocess.run([str(env_dir / "bin" / "sec-hpo"), "paper", "--scale", "tiny.yaml", "--benchmark", "grid",
                           "--out", "out", "--no-progress"], capture_output=True, text=True, cwd=work, env=env,
                          timeout=1200)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert (work / "out" / "grid" / "index.html").is_file()
    # the sweep's status: each method's one cell done
    assert re.search(r"sec-ddpg +done 1,", done.stdout) and re.search(r"\n +ddpg +done 1,", done.stdout), done.stdout
