"""Seed sweeps as a kind of study problem: the study's trials are the enqueued cells
(configuration, method, seed), each trains one agent and scores it on every test case.

A cell never runs twice: the cells are enqueued once (hpo.sweeps), a worker takes only queued
trials (`queued_only`), and a cell's finished run directory is complete or absent — training
happens in `<dir>.partial`, which is renamed to `<dir>` only after `cell.json` (every metric) is
written. A cell whose directory is complete (its process died after the rename, before the storage
heard of it) is read back, not trained again. A cell that fails (divergence, a bug, bad data)
records its error and fails alone; `sweep resume` re-queues it up to the lease's retry cap.

With `engine: batched` a worker claims up to `batch_size` queued cells of one configuration and
method (hpo.workers.claim_batch: each stays its own trial, with its own lease) and trains their
seeds as one batch (hpo.batched), each into its own `.partial` directory; then each cell is scored
and stored as above. The cells of a diverged seed fail with the reason and the others are trained
again without them, in the same trials (the engine couples no seeds: their results are the same).
The engine has no checkpoints: a `.partial` directory left by a killed batch is trained anew.
The engine and batch size are the sweep's settings, not part of its fingerprint: an agent does
not depend on the engine that trained it beyond float32 round-off (tests/test_engine.py).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import optuna

from envs.errors import InputError
from hpo import schema
from hpo.studies.parse import check_keys, count, mapping
from hpo.studies.problems import Problem, make_test_case
from hpo.workers import BatchObjective

CELL_FILE = "cell.json"
COMPLETE_MARKER = "COMPLETE"


@dataclass(frozen=True)
class SweepConfig:
    """One configuration a sweep trains, per method its validated hyperparameters."""

    label: str                                   # "paper", a file stem, "trial17"
    configs: dict[str, dict[str, Any]]           # method -> validated config
    tuning_value: float | None = None            # the study trial's value (study:NAME sources)
    tuning_trial: int | None = None


@dataclass(frozen=True)
class SweepProblem(Problem):
    KEYS: ClassVar[list[str]] = ["algo", "steps", "methods", "seeds", "configs", "test_cases", "root", "source",
                                 "tuning_seeds", "engine", "batch_size"]
    queued_only: ClassVar[bool] = True
    launch_hint: ClassVar[str] = "sweeps are created by `sec-hpo sweep run`"

    algo: str
    steps: int
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    configs: tuple[SweepConfig, ...]
    test_cases: tuple[str, ...]
    root: str                                    # directory of the cells' run directories
    source: str = "paper"                        # what --config said
    tuning_seeds: tuple[int, ...] = ()           # seeds the source study tuned on
    fixed: dict[str, Any] = field(default_factory=dict)
    engine: str = "sb3"                          # schema.ENGINES
    batch_size: int = 8                          # batched: cells trained as one batch, at most

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> SweepProblem:
        configs = []
        for entry in data.get("configs") or []:
            entry = mapping("configs[]", entry)
            check_keys(entry, SweepConfig, "configs[].")
            configs.append(SweepConfig(entry["label"], {m: schema.validate(c, m, data["algo"])
                                                        for m, c in entry["configs"].items()},
                                       entry.get("tuning_value"), entry.get("tuning_trial")))
        return cls(algo=schema.check_choice("algo", data["algo"], schema.ALGOS),
                   steps=count("steps", data["steps"], 1), methods=tuple(data["methods"]),
                   seeds=tuple(int(s) for s in data["seeds"]), configs=tuple(configs),
                   test_cases=tuple(data["test_cases"]), root=str(data["root"]), source=str(data.get("source", "")),
                   tuning_seeds=tuple(int(s) for s in data.get("tuning_seeds") or ()),
                   **check_engine(data.get("engine"), data.get("batch_size"), benchmark, data["algo"]))

    @property
    def searched(self) -> list[str]:
        return []

    @property
    def primary_test_case(self) -> str:
        """The test case whose mean reward is a cell's trial value (steady state where there is one)."""
        return "steady-state" if "steady-state" in self.test_cases else self.test_cases[0]

    def to_dict(self) -> dict[str, Any]:
        return {"algo": self.algo, "steps": self.steps, "methods": list(self.methods), "seeds": list(self.seeds),
                "configs": [asdict(c) for c in self.configs], "test_cases": list(self.test_cases),
                "root": self.root, "source": self.source, "tuning_seeds": list(self.tuning_seeds),
                "engine": self.engine, "batch_size": self.batch_size}

    def problem_signature(self) -> dict[str, Any]:
        # the seeds are not part of it: a sweep grows by more seeds of the same configuration
        return {"algo": self.algo, "steps": self.steps, "methods": list(self.methods),
                "configs": {c.label: c.configs for c in self.configs}, "test_cases": list(self.test_cases)}

    def search_signature(self) -> dict[str, str]:
        return {}

    def check_pruner(self, pruner) -> None:
        if pruner.name != "none":
            raise InputError("a sweep prunes nothing: every cell trains to its budget")

    def objective(self, definition) -> CellObjective:
        return BatchedCellObjective(definition) if self.engine == "batched" else CellObjective(definition)

    def paper_params(self, definition) -> dict[str, Any]:
        raise InputError("a sweep has no search space to enqueue the paper's configuration into")

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        cell = trial.user_attrs.get("cell")
        return self.config(cell["config"], cell["method"]) if cell else {}

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        cell = trial.user_attrs["cell"]
        return {"benchmark": definition.benchmark, "method": cell["method"], "algo": self.algo, "steps": self.steps,
                "seed": cell["seed"], "config": self.config(cell["config"], cell["method"])}

    # --- cells ------------------------------------------------------------------------------------

    def config(self, label: str, method: str) -> dict[str, Any]:
        return next(c for c in self.configs if c.label == label).configs[method]

    def cells(self, benchmark: str) -> list[dict[str, Any]]:
        """Every cell in a fixed order: configuration, method, seed."""
        return [self.cell(benchmark, c.label, method, seed)
                for c in self.configs for method in self.methods for seed in self.seeds]

    def cell(self, benchmark: str, label: str, method: str, seed: int) -> dict[str, Any]:
        spec = schema.RunSpec(benchmark, method, self.algo, self.steps, self.config(label, method))
        return {"config": label, "method": method, "seed": seed, "key": cell_key(spec, seed)}

    def run_dir(self, benchmark: str, cell: dict[str, Any]) -> Path:
        from hpo.runs import run_id
        spec = schema.RunSpec(benchmark, cell["method"], self.algo, self.steps, self.config(cell["config"], cell["method"]))
        return Path(self.root) / cell["config"] / f"{run_id(spec, cell['seed'])}-{cell['key'][:10]}"


MAX_BATCH = 4096


def check_engine(engine: Any, batch_size: Any, benchmark: str, algo: str) -> dict[str, Any]:
    """A sweep's engine settings (None: the defaults); InputError for what the engine cannot train."""
    engine = schema.check_choice("--engine", SweepProblem.engine if engine is None else engine, schema.ENGINES)
    if engine == "batched":
        from hpo.batched import check_supported
        check_supported(benchmark, algo)
    batch_size = count("--batch-size", SweepProblem.batch_size if batch_size is None else batch_size, 1, MAX_BATCH)
    return {"engine": engine, "batch_size": batch_size}


def cell_key(spec: schema.RunSpec, seed: int) -> str:
    """What makes a cell: benchmark, method, algorithm, the resolved configuration, seed, steps."""
    text = json.dumps({"benchmark": spec.benchmark, "method": spec.method, "algo": spec.algo, "config": spec.config,
                       "seed": int(seed), "steps": spec.steps}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class CellObjective:
    """Train one cell's agent into its run directory and score it on every test case of the sweep."""

    def __init__(self, definition):
        self.definition, self.problem = definition, definition.problem
        self.test_cases = {name: make_test_case(definition.benchmark, name, {}) for name in self.problem.test_cases}

    def __call__(self, trial: optuna.Trial) -> float:
        cell = trial.user_attrs["cell"]
        final = self.problem.run_dir(self.definition.benchmark, cell)
        try:
            outcome = read_cell(final) or self._train_and_score(trial, cell, final)
        except Exception as exc:      # a failed cell fails alone (module docstring)
            outcome = exc
        return self._record(trial, outcome)

    def _record(self, trial: optuna.Trial, outcome: dict[str, Any] | Exception) -> float:
        """The cell's result (or why it failed) on its trial; the trial's value."""
        if isinstance(outcome, Exception):
            trial.set_user_attr("error", f"{type(outcome).__name__}: {str(outcome)[:500]}")
            trial.set_user_attr("error_trace", "".join(traceback.format_exception(outcome, limit=8))[-2000:])
            return math.nan
        for key in ("metrics", "run_dir", "train_s", "eval_s", "steps_per_s", "git_revision"):
            trial.set_user_attr(key, outcome[key])
        return outcome["metrics"][self.problem.primary_test_case]["mean_reward"]

    def spec(self, cell: dict[str, Any]) -> schema.RunSpec:
        p = self.problem
        return schema.RunSpec(self.definition.benchmark, cell["method"], p.algo, p.steps,
                              p.config(cell["config"], cell["method"]))

    def _train_and_score(self, trial: optuna.Trial, cell: dict[str, Any], final: Path) -> dict[str, Any]:
        from hpo.training import train, worker_device

        spec = self.spec(cell)
        partial = partial_dir(final)
        partial.parent.mkdir(parents=True, exist_ok=True)
        every = max(1, spec.steps // 20)
        start = time.perf_counter()
        trained = train(spec, seed=cell["seed"], out_dir=partial, resume=True, progress=False,
                        device=worker_device(), eval_every=every,
                        eval_callback=lambda model, step: trial.set_user_attr("progress_steps", step))
        return self._score_and_store(trained.model, spec, cell, final, time.perf_counter() - start,
                                     trained.steps_per_s)

    def _score_and_store(self, model, spec: schema.RunSpec, cell: dict[str, Any], final: Path, train_s: float,
                         steps_per_s: float) -> dict[str, Any]:
        """Score the cell's trained `model` on every test case, write cell.json and the COMPLETE
        marker into its .partial directory and rename that to `final`."""
        from hpo.evaluation import evaluate_model
        from hpo.runs import git_revision

        start = time.perf_counter()
        metrics = {}
        for name, case in self.test_cases.items():
            result = evaluate_model(model, spec, case)
            if not math.isfinite(result.mean_reward):
                raise FloatingPointError(f"{name}: non-finite mean reward {result.mean_reward}")
            metrics[name] = result.summary()
        result = {"cell": cell, "metrics": metrics, "run_dir": str(final), "train_s": round(train_s, 3),
                  "eval_s": round(time.perf_counter() - start, 3), "steps_per_s": steps_per_s,
                  "git_revision": git_revision()}
        partial = partial_dir(final)
        (partial / CELL_FILE).write_text(json.dumps(result, indent=2) + "\n")
        (partial / COMPLETE_MARKER).write_text("")
        _fsync_dir(partial)
        os.rename(partial, final)      # atomic: the directory is complete under its final name or absent
        return result


class BatchedCellObjective(CellObjective, BatchObjective):
    """CellObjective for a batch of cells of one configuration and method, their seeds trained as
    one batch (module docstring). `train_s` and `steps_per_s` of a cell are its batch's."""

    def __init__(self, definition):
        super().__init__(definition)
        self.batch_size = self.problem.batch_size

    def group(self, trial: optuna.trial.FrozenTrial) -> tuple[str, str]:
        cell = trial.user_attrs["cell"]
        return cell["config"], cell["method"]

    def __call__(self, trials: list[optuna.Trial]) -> list[float]:
        cells = [trial.user_attrs["cell"] for trial in trials]
        finals = [self.problem.run_dir(self.definition.benchmark, cell) for cell in cells]
        outcomes: list[dict[str, Any] | Exception | None] = []
        for final in finals:
            try:
                outcomes.append(read_cell(final))
            except Exception as exc:
                outcomes.append(exc)
        todo = [i for i, outcome in enumerate(outcomes) if outcome is None]
        if todo:
            batch = self._train_batch([cells[i] for i in todo], [finals[i] for i in todo], [trials[i] for i in todo])
            for i, outcome in zip(todo, batch):
                outcomes[i] = outcome
        return [self._record(trial, outcome) for trial, outcome in zip(trials, outcomes)]

    def _train_batch(self, cells: list[dict[str, Any]], finals: list[Path],
                     trials: list[optuna.Trial]) -> list[dict[str, Any] | Exception]:
        """Train the cells' seeds as one batch and score each; per cell its result or its error.
        The batch's progress is each running cell's progress_steps (`sweep status`)."""
        from hpo import batched
        from hpo.evaluation import load_agent
        from hpo.runs import RunDirectory
        from hpo.training import TrainingDiverged, worker_device

        spec = self.spec(cells[0])
        device = worker_device()
        partials = {cell["seed"]: partial_dir(final) for cell, final in zip(cells, finals)}

        def train(seeds: list[int]) -> float:
            for seed in seeds:
                # what a killed batch or a diverged one left: the engine has no checkpoint to resume
                shutil.rmtree(partials[seed], ignore_errors=True)
                partials[seed].parent.mkdir(parents=True, exist_ok=True)
            running = [trial for trial, cell in zip(trials, cells) if cell["seed"] in seeds]

            def report(steps: int) -> None:
                for trial in running:
                    trial.set_user_attr("progress_steps", steps)

            start = time.perf_counter()
            batched.train_batched_into(spec, seeds, [partials[seed] for seed in seeds], progress=False, device=device,
                                       on_progress=report)
            return time.perf_counter() - start

        try:
            train_s, diverged = batched.train_dropping_diverged(train, [cell["seed"] for cell in cells])
        except Exception as exc:      # the batch failed: each of its cells fails alone
            return [exc] * len(cells)
        outcomes: list[dict[str, Any] | Exception] = []
        for cell, final in zip(cells, finals):
            seed = cell["seed"]
            try:
                if seed in diverged:
                    raise TrainingDiverged(diverged[seed], seeds=[seed])
                model = load_agent(partials[seed]).model
                steps_per_s = RunDirectory(partials[seed]).status()["steps_per_s"]
                outcomes.append(self._score_and_store(model, spec, cell, final, train_s, steps_per_s))
            except Exception as exc:
                outcomes.append(exc)
        return outcomes


def partial_dir(final: Path) -> Path:
    """Where a cell trains before its directory is complete."""
    return final.with_name(final.name + ".partial")


def read_cell(run_dir: Path) -> dict[str, Any] | None:
    """The stored result of a complete cell directory, None where there is none."""
    if not (run_dir / COMPLETE_MARKER).is_file():
        if run_dir.exists():        # a directory under the final name without the marker is not ours
            shutil.rmtree(run_dir)
        return None
    return json.loads((run_dir / CELL_FILE).read_text())


def _fsync_dir(path: Path) -> None:
    for item in (*path.iterdir(), path):
        if item.is_file() or item == path:
            fd = os.open(item, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
