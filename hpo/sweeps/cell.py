"""What a sweep's worker runs per cell: train its agent into its run directory and score it on
every test case of the sweep (hpo.sweeps.problem.SweepProblem.objective builds these).

A cell never runs twice: the cells are enqueued once (hpo.sweeps.engine), a worker takes only
queued trials, and a cell's finished run directory is complete or absent — training happens in
`<dir>.partial`, which is renamed to `<dir>` only after `cell.json` (every metric) is written. A
cell whose directory is complete (its process died after the rename, before the storage heard of
it) is read back, not trained again. A cell that fails (divergence, a bug, bad data) records its
error and fails alone; `sweep resume` re-queues it up to the lease's retry cap.

With `engine: batched` a worker claims up to `batch_size` queued cells of one variant and method
(hpo.execution.workers.claim_batch: each stays its own trial, with its own lease) and trains
their seeds as one batch (hpo.agents.batched), each into its own `.partial` directory; then the
batch's agents are scored as one batch (hpo.agents.evaluation.evaluate_models: each agent's own
floats; an agent whose scoring fails is scored again alone and fails alone), and each cell is
stored as above. The cells of a diverged seed fail with the reason and the
others are trained again without them, in the same trials (the engine couples no seeds: their
results are the same). With `engine: population` a batch may hold cells of any variants and
methods (PopulationCellObjective: one population, each member computing what it computes
alone). The engines have no checkpoints: a `.partial` directory left by a killed batch is
trained anew. The engine and batch size are the sweep's settings, not part of its fingerprint:
an agent does not depend on the engine that trained it beyond float32 round-off.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import traceback
from pathlib import Path
from typing import Any

import optuna

from envs.errors import InputError
from hpo.agents.batched import training as batched_training
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.evaluation import evaluate_models, load_agent
from hpo.agents.rundir import RunDirectory
from hpo.agents.training import train
from hpo.common import files
from hpo.common.provenance import git_revision
from hpo.execution.workers import BatchObjective
from hpo.studies.problem import make_test_case
from hpo.sweeps.cells import Cell

CELL_FILE = "cell.json"
COMPLETE_MARKER = "COMPLETE"
Outcome = dict[str, Any] | Exception       # a cell's stored result, or why it failed


class CellObjective:
    """Train one cell's agent into its run directory and score it on every test case of the sweep."""

    def __init__(self, definition, device: str = "cpu"):
        self.definition, self.problem, self.device = definition, definition.problem, device
        self.test_cases = {name: make_test_case(definition.benchmark, name, {}) for name in self.problem.test_cases}

    def __call__(self, trial: optuna.Trial) -> float:
        cell = self.problem.cell(trial.user_attrs["cell"])
        final = self.problem.run_dir(cell)
        try:
            outcome = read_cell(final, cell) or self._train_and_score(trial, cell, final)
        except Exception as exc:      # a failed cell fails alone (module docstring)
            outcome = exc
        return self._record(trial, outcome)

    def _record(self, trial: optuna.Trial, outcome: Outcome) -> float:
        """The cell's result (or why it failed) on its trial; the trial's value."""
        if isinstance(outcome, Exception):
            trial.set_user_attr("error", f"{type(outcome).__name__}: {str(outcome)[:500]}")
            trial.set_user_attr("error_trace", "".join(traceback.format_exception(outcome, limit=8))[-2000:])
            return math.nan
        for key in ("metrics", "run_dir", "train_s", "eval_s", "steps_per_s", "git_revision"):
            trial.set_user_attr(key, outcome[key])
        return outcome["metrics"][self.problem.primary_test_case]["mean_reward"]

    def _train_and_score(self, trial: optuna.Trial, cell: Cell, final: Path) -> dict[str, Any]:
        partial = partial_dir(final)
        partial.parent.mkdir(parents=True, exist_ok=True)
        every = max(1, cell.spec.steps // 20)
        start = time.perf_counter()
        trained = train(cell.spec, seed=cell.seed, out_dir=partial, resume=True, progress=False,
                        device=self.device, eval_every=every,
                        eval_callback=lambda model, step: trial.set_user_attr("progress_steps", step))
        train_s, start = time.perf_counter() - start, time.perf_counter()
        metrics = self._scores([trained.model], cell.spec)[0]
        if isinstance(metrics, Exception):
            raise metrics
        return self._store(cell, final, metrics, train_s, time.perf_counter() - start, trained.steps_per_s)

    def _scores(self, models: list, spec) -> list[dict[str, Any] | Exception]:
        """Per model (all trained as `spec` says) its metrics on every test case of the sweep, or
        why it has none. The models' episodes run as one batch (evaluate_models: the floats of
        each model alone); where that fails (one model's non-finite action stops the batch), each
        model is scored alone, so the failure is its own."""
        try:
            results = {name: evaluate_models(models, spec, case) for name, case in self.test_cases.items()}
        except Exception as exc:
            if len(models) == 1:
                return [exc]
            return [self._scores([model], spec)[0] for model in models]
        scores: list[dict[str, Any] | Exception] = []
        for k in range(len(models)):
            bad = [name for name, per_model in results.items() if not math.isfinite(per_model[k].mean_reward)]
            scores.append(FloatingPointError(f"{bad[0]}: non-finite mean reward {results[bad[0]][k].mean_reward}")
                          if bad else {name: per_model[k].summary() for name, per_model in results.items()})
        return scores

    def _store(self, cell: Cell, final: Path, metrics: dict[str, Any], train_s: float, eval_s: float,
               steps_per_s: float) -> dict[str, Any]:
        """Write the cell's result (its `metrics` on every test case) as cell.json and the COMPLETE
        marker into its .partial directory and rename that to `final`."""
        result = {"cell": cell.attrs(), "metrics": metrics, "run_dir": str(final), "train_s": round(train_s, 3),
                  "eval_s": round(eval_s, 3), "steps_per_s": steps_per_s, "git_revision": git_revision()}
        result["checksum"] = result_checksum(result)
        partial = partial_dir(final)
        (partial / CELL_FILE).write_text(json.dumps(result, indent=2) + "\n")
        (partial / COMPLETE_MARKER).write_text("")
        _fsync_dir(partial)
        os.rename(partial, final)      # atomic: the directory is complete under its final name or absent
        return result


class BatchedCellObjective(CellObjective, BatchObjective):
    """CellObjective for a batch of cells of one variant and method, their seeds trained as one
    batch (module docstring). `train_s` and `steps_per_s` of a cell are its batch's."""

    def __init__(self, definition, device: str = "cpu"):
        super().__init__(definition, device)
        self.batch_size = self.problem.batch_size

    def group(self, trial: optuna.trial.FrozenTrial) -> tuple[str, str]:
        attrs = trial.user_attrs["cell"]
        return attrs["config"], attrs["method"]

    def __call__(self, trials: list[optuna.Trial]) -> list[float]:
        cells = [self.problem.cell(trial.user_attrs["cell"]) for trial in trials]
        finals = [self.problem.run_dir(cell) for cell in cells]
        outcomes: list[Outcome | None] = []
        for cell, final in zip(cells, finals):
            try:
                outcomes.append(read_cell(final, cell))
            except Exception as exc:
                outcomes.append(exc)
        todo = [i for i, outcome in enumerate(outcomes) if outcome is None]
        if todo:
            batch = self._train_batch([cells[i] for i in todo], [finals[i] for i in todo], [trials[i] for i in todo])
            for i, outcome in zip(todo, batch):
                outcomes[i] = outcome
        return [self._record(trial, outcome) for trial, outcome in zip(trials, outcomes)]

    def _train_batch(self, cells: list[Cell], finals: list[Path], trials: list[optuna.Trial]) -> list[Outcome]:
        """Train the cells' seeds as one batch and score each; per cell its result or its error.
        The batch's progress is each running cell's progress_steps (`sweep status`)."""
        spec = cells[0].spec
        partials = {cell.seed: partial_dir(final) for cell, final in zip(cells, finals)}

        def train_seeds(seeds: list[int]) -> float:
            for seed in seeds:
                # what a killed batch or a diverged one left: the engine has no checkpoint to resume
                shutil.rmtree(partials[seed], ignore_errors=True)
                partials[seed].parent.mkdir(parents=True, exist_ok=True)
            running = [trial for trial, cell in zip(trials, cells) if cell.seed in seeds]

            def report(steps: int) -> None:
                for trial in running:
                    trial.set_user_attr("progress_steps", steps)

            start = time.perf_counter()
            batched_training.train_batched_into(spec, seeds, [partials[seed] for seed in seeds], progress=False,
                                                device=self.device, on_progress=report)
            return time.perf_counter() - start

        try:
            train_s, diverged = batched_training.train_dropping_diverged(train_seeds, [cell.seed for cell in cells])
        except Exception as exc:      # the batch failed: each of its cells fails alone
            return [exc] * len(cells)
        return self._score_trained(cells, finals, [partials[cell.seed] for cell in cells],
                                   {i: diverged[cell.seed] for i, cell in enumerate(cells) if cell.seed in diverged},
                                   train_s)

    def _score_trained(self, cells: list[Cell], finals: list[Path], partials: list[Path], diverged: dict[int, str],
                       train_s: float) -> list[Outcome]:
        """Per cell of a trained batch its stored result (its agent in partials[i], scored and
        stored) or its error (diverged: why cell i diverged). The cells of one spec (a batch's
        seeds; a population's cells of one configuration and method) are scored as one batch;
        `eval_s` of a cell is its group's."""
        outcomes: list[Outcome | None] = [None] * len(cells)
        loaded: dict[int, tuple[Any, float]] = {}
        for i, cell in enumerate(cells):
            try:
                if i in diverged:
                    raise TrainingDiverged(diverged[i], seeds=[cell.seed])
                loaded[i] = load_agent(partials[i]).model, RunDirectory(partials[i]).status()["steps_per_s"]
            except Exception as exc:
                outcomes[i] = exc
        groups: list[list[int]] = []
        for i in loaded:
            group = next((g for g in groups if cells[g[0]].spec == cells[i].spec), None)
            if group is None:
                groups.append([i])
            else:
                group.append(i)
        for group in groups:
            start = time.perf_counter()
            scores = self._scores([loaded[i][0] for i in group], cells[group[0]].spec)
            eval_s = time.perf_counter() - start
            for i, metrics in zip(group, scores):
                try:
                    if isinstance(metrics, Exception):
                        raise metrics
                    outcomes[i] = self._store(cells[i], finals[i], metrics, train_s, eval_s, loaded[i][1])
                except Exception as exc:
                    outcomes[i] = exc
        return outcomes


class PopulationCellObjective(BatchedCellObjective):
    """BatchedCellObjective for cells of any variants and methods of the sweep (of its one
    algorithm), trained as one population (hpo.agents.batched.population: each member the agent
    it is alone, bit for bit, whatever its batchmates); each cell is then scored and stored on its
    own. A diverged member's cell fails with the reason, the others are trained again without it.
    `train_s` of a cell is its population's; `steps_per_s` its own steps over that time."""

    def group(self, trial: optuna.trial.FrozenTrial) -> int:
        return 0             # any queued cells of the sweep share a population

    def _train_batch(self, cells: list[Cell], finals: list[Path], trials: list[optuna.Trial]) -> list[Outcome]:
        from hpo.agents.batched.population import Member
        from hpo.agents.batched.population_training import train_population_into

        partials = [partial_dir(final) for final in finals]
        for partial in partials:
            # what a killed population left: the engine has no checkpoint to resume
            shutil.rmtree(partial, ignore_errors=True)
            partial.parent.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        try:
            def report(steps: dict[int, int]) -> None:      # each running cell's progress (`sweep status`)
                for i, done in steps.items():
                    trials[i].set_user_attr("progress_steps", done)

            _, diverged = train_population_into([Member(cell.spec, cell.seed) for cell in cells], partials,
                                                self.device, on_progress=report)
        except Exception as exc:      # the population failed: each of its cells fails alone
            return [exc] * len(cells)
        return self._score_trained(cells, finals, partials, diverged, time.perf_counter() - start)


def partial_dir(final: Path) -> Path:
    """Where a cell trains before its directory is complete."""
    return final.with_name(final.name + ".partial")


def result_checksum(result: dict[str, Any]) -> str:
    """SHA-256 of a cell result's cell, metrics and run directory: an edited or damaged cell.json
    no longer matches it (not a signature: it catches edits and damage, not a forger who
    recomputes it, who could as well edit the database)."""
    text = json.dumps({key: result.get(key) for key in ("cell", "metrics", "run_dir")}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def read_cell(run_dir: Path, cell: Cell) -> dict[str, Any] | None:
    """The stored result of `cell`'s complete directory, None where there is none. A cell.json that
    is not `cell`'s (another key or seed) or fails its checksum is not trusted: the cell fails
    with the reason (InputError), and its directory is left for a look; removing it trains the
    cell again at the next `sweep resume`."""
    if not (run_dir / COMPLETE_MARKER).is_file():
        if run_dir.exists():        # a directory under the final name without the marker is not ours
            shutil.rmtree(run_dir)
        return None
    result = json.loads(files.read_bytes(run_dir / CELL_FILE, files.JSON_MAX))
    problem = _mismatch(result, cell)
    if problem is not None:
        raise InputError(f"{run_dir / CELL_FILE} is not trusted: {problem}; remove {run_dir} to train the cell "
                         "again")
    return result


def _mismatch(result: Any, cell: Cell) -> str | None:
    """Why `result` is not `cell`'s untouched result, None when it is."""
    if not isinstance(result, dict) or not isinstance(result.get("cell"), dict):
        return "not a cell result"
    stored = result["cell"]
    for key in ("key", "seed", "method", "config"):
        if stored.get(key) != cell.attrs()[key]:
            return f"its {key} is {str(stored.get(key))[:40]!r}, the cell's {str(cell.attrs()[key])[:40]!r}"
    if result.get("checksum") != result_checksum(result):
        return "its checksum does not match its metrics (edited or damaged)"
    if not isinstance(result.get("metrics"), dict):
        return "no metrics"
    return None


def _fsync_dir(path: Path) -> None:
    for item in (*path.iterdir(), path):
        if item.is_file() or item == path:
            fd = os.open(item, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
