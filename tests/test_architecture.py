"""The layout's promises, checked on the source: the import graph of envs/, hpo/ and reports/ has
no cycle (function-level imports included), modules and functions stay short, and the commands
that only read import no torch, stable-baselines3 or gym-electric-motor."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import REPO

PACKAGES = ("envs", "hpo", "reports", "studies")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
HEAVY = ("torch", "stable_baselines3", "gym_electric_motor")


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            found[name.removesuffix(".__init__")] = path
    return found


def imported(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `name` imports, at any depth of its code (the module itself left out)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            targets.add(base)
            targets.update(f"{base}.{alias.name}" for alias in node.names)
    resolved = set()
    for target in targets:
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            resolved.add(target)
    return resolved


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}      # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_import_graph_has_no_cycle_function_level_imports_included():
    known = modules()
    graph = {name: imported(name, path, known) for name, path in known.items()}
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_cycle_finder_finds_a_cycle():
    # the walk above must be able to fail: a two-module loop through a function-level import
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_modules_and_functions_stay_short():
    long = []
    for name, path in modules().items():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long.append(f"module {name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                # an argparse builder (a command's `register`) is a list of options, not logic
                if name.startswith("hpo.cli.") and node.name == "register":
                    continue
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"function {name}.{node.name}: {lines} lines")
    assert not long, "; ".join(long)


@pytest.mark.parametrize("argv", [["--help"], ["study", "list"], ["sweep", "status", "nosuch"], ["sweep", "list"],
                                  ["study", "--help"], ["train", "--help"]])
@pytest.mark.slow
def test_reading_commands_import_no_torch_sb3_or_gem(tmp_path, argv):
    storage = [] if "--help" in argv else ["--storage", f"sqlite:///{tmp_path / 'none.db'}"]
    code = ("import sys\nfrom hpo.cli.main import main\n"
            f"try:\n    main({argv + storage!r})\nexcept SystemExit:\n    pass\n"
            f"print('HEAVY', sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert "HEAVY []" in out.stdout, out.stdout[-500:] + out.stderr[-500:]


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A database with a PI study and a sweep, both created with their trials queued (nothing run)."""
    from hpo.cli.main import main
    from hpo.sweeps import engine as sweep_engine

    from helpers import pi_study
    work = tmp_path_factory.mktemp("stored")
    url = f"sqlite:///{work / 'studies.db'}"
    assert main(["study", "launch", str(pi_study(work / "pi.yaml", trials=2, workers=1)), "--create-only",
                 "--storage", url]) == 0
    sweep_engine.run(seeds="0-1", steps=100, name="s", storage_url=url, root=work / "runs", create_only=True)
    return url


@pytest.mark.parametrize("argv", [["study", "list"], ["study", "status", "pi"], ["study", "trials", "pi"],
                                  ["sweep", "status", "s"], ["sweep", "status", "s", "--json"], ["sweep", "list"]])
@pytest.mark.slow
def test_reading_commands_on_a_real_database_import_no_torch_sb3_or_gem(stored, tmp_path, argv):
    code = ("import sys\nfrom hpo.cli.main import main\n"
            f"code = main({argv + ['--storage', stored]!r})\n"
            f"print('CODE', code, 'HEAVY', sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert "CODE 0 HEAVY []" in out.stdout, out.stdout[-500:] + out.stderr[-500:]
