"""Seed sweeps as a kind of study problem: the study's trials are the enqueued cells (variant,
method, seed); each trains one agent and scores it on every test case (hpo.sweeps.cell).

A variant is one configuration a sweep trains, with per method its validated hyperparameters
(`Variant`: from the paper, a run file, or a study's trial; hpo.sweeps.variants). A cell is one
(variant, method, seed) with its `RunSpec` and its key (`Cell`, built once per process from the
definition: `SweepProblem.cells()` when the sweep enqueues them, `SweepProblem.cell(attrs)` from
a trial's stored attrs). The stored formats keep their original key names: a trial's "cell"
attrs say "config" for the variant's label, the definition says "configs" for the variants.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

import optuna

from envs.errors import InputError
from hpo.agents import schema
from hpo.agents.rundir import run_id
from hpo.studies.parse import check_keys, count, mapping
from hpo.studies.problem import Problem
from hpo.sweeps.cells import Cell, Variant, cell_key

MAX_BATCH = schema.MAX_BATCH
# sb3: one stable-baselines3 agent per cell; batched: cells of one variant and method as one batch;
# population: cells of any variants and methods as one population (hpo.sweeps.cell)
SWEEP_ENGINES = schema.POPULATION_ENGINES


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
    variants: tuple[Variant, ...]
    test_cases: tuple[str, ...]
    root: str                                    # directory of the cells' run directories
    source: str = "paper"                        # what --config said
    tuning_seeds: tuple[int, ...] = ()           # seeds the source study tuned on
    fixed: dict[str, Any] = field(default_factory=dict)
    engine: str = "sb3"                          # SWEEP_ENGINES
    batch_size: int = 8                          # batched, population: cells trained as one batch, at most
    benchmark: str = "grid"                      # the definition's (not stored twice)

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> SweepProblem:
        variants = []
        for entry in data.get("configs") or []:
            entry = mapping("configs[]", entry)
            check_keys(entry, Variant, "configs[].")
            variants.append(Variant(entry["label"], {m: schema.validate(c, m, data["algo"])
                                                     for m, c in entry["configs"].items()},
                                    entry.get("tuning_value"), entry.get("tuning_trial")))
        return cls(algo=schema.check_choice("algo", data["algo"], schema.ALGOS),
                   steps=count("steps", data["steps"], 1), methods=tuple(data["methods"]),
                   seeds=tuple(int(s) for s in data["seeds"]), variants=tuple(variants), benchmark=benchmark,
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
                "configs": [asdict(v) for v in self.variants], "test_cases": list(self.test_cases),
                "root": self.root, "source": self.source, "tuning_seeds": list(self.tuning_seeds),
                "engine": self.engine, "batch_size": self.batch_size}

    def problem_signature(self) -> dict[str, Any]:
        # the seeds are not part of it: a sweep grows by more seeds of the same configuration
        return {"algo": self.algo, "steps": self.steps, "methods": list(self.methods),
                "configs": {v.label: v.configs for v in self.variants}, "test_cases": list(self.test_cases)}

    def search_signature(self) -> dict[str, str]:
        return {}

    def check_pruner(self, pruner) -> None:
        if pruner.name != "none":
            raise InputError("a sweep prunes nothing: every cell trains to its budget")

    def objective(self, definition, device: str = "cpu"):
        from hpo.sweeps import cell  # torch and SB3: only where cells run
        kind = {"sb3": cell.CellObjective, "batched": cell.BatchedCellObjective,
                "population": cell.PopulationCellObjective}[self.engine]
        return kind(definition, device)

    def paper_params(self, definition) -> dict[str, Any]:
        raise InputError("a sweep has no search space to enqueue the paper's configuration into")

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        attrs = trial.user_attrs.get("cell")
        return dict(self.cell(attrs).spec.config) if attrs else {}

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        cell = self.cell(trial.user_attrs["cell"])
        return {"benchmark": self.benchmark, "method": cell.method, "algo": self.algo, "steps": self.steps,
                "seed": cell.seed, "config": dict(cell.spec.config)}

    # --- cells ------------------------------------------------------------------------------------

    @cached_property
    def specs(self) -> dict[tuple[str, str], schema.RunSpec]:
        """(variant label, method) -> what its cells train, built once."""
        return {(v.label, method): schema.RunSpec(self.benchmark, method, self.algo, self.steps, v.configs[method])
                for v in self.variants for method in self.methods if method in v.configs}

    def cells(self) -> list[Cell]:
        """Every cell in a fixed order: variant, method (those the variant has), seed."""
        return [self._cell(label, method, seed) for label, method in self.specs for seed in self.seeds]

    def cell(self, attrs: dict[str, Any]) -> Cell:
        """The cell a trial stores in its "cell" attrs."""
        return self._cell(attrs["config"], attrs["method"], int(attrs["seed"]))

    def _cell(self, label: str, method: str, seed: int) -> Cell:
        spec = self.specs[label, method]
        return Cell(label, method, seed, cell_key(spec, seed), spec)

    def run_dir(self, cell: Cell) -> Path:
        """The cell's directory, always inside root: a label read from a database is checked here,
        so a forged one ('..', 'a/b') cannot place a cell elsewhere."""
        if cell.variant in ("", ".", "..") or "/" in cell.variant or "\\" in cell.variant or "\0" in cell.variant:
            raise InputError(f"sweep variant label {cell.variant[:60]!r} is not a folder name (a damaged database?)")
        return Path(self.root) / cell.variant / f"{run_id(cell.spec, cell.seed)}-{cell.key[:10]}"


def check_engine(engine: Any, batch_size: Any, benchmark: str, algo: str) -> dict[str, Any]:
    """A sweep's engine settings (None: the defaults); InputError for what the engine cannot train."""
    engine = schema.check_choice("--engine", SweepProblem.engine if engine is None else engine, SWEEP_ENGINES)
    if engine != "sb3":
        schema.check_batched_supported(benchmark, algo)
    batch_size = count("--batch-size", SweepProblem.batch_size if batch_size is None else batch_size, 1, MAX_BATCH)
    return {"engine": engine, "batch_size": batch_size}
