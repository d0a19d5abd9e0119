"""What a kind of study problem offers the engine. A study's definition holds one problem object,
which knows the definition keys it owns (`KEYS`), how to parse and sign them, how a trial runs
(`objective`), the paper's parameters (`paper_params`), the settings a trial ran with
(`trial_config`) and what the best trial's run file says (`best_run_file`). The engine
(hpo.studies.engine) calls these and never asks which kind it has; the kinds are listed as data
in hpo.studies.kinds.
"""
from __future__ import annotations

import math
from typing import Any, Callable, ClassVar

import optuna

from envs.errors import InputError
from envs.registry import benchmark_names, get_benchmark
from hpo.agents import schema


class Problem:
    """What a kind of study problem offers the engine (see the module docstring)."""

    KEYS: ClassVar[list[str]] = []
    queued_only: ClassVar[bool] = False    # workers run only enqueued trials (sweep cells), never sample new ones
    launch_hint: ClassVar[str | None] = None   # why `study launch` cannot make this kind, if it cannot
    shared_seeds: ClassVar[bool] = False   # every trial evaluates the pool's first seeds (else its own draw)
    fixed: dict[str, Any]
    report_every: int = 1              # training steps between intermediate values (pruners' step unit)

    @classmethod
    def parse(cls, data: dict[str, Any], benchmark: str, method: str) -> Problem:
        raise NotImplementedError

    @property
    def searched(self) -> list[str]:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def problem_signature(self) -> dict[str, Any]:
        """What, beyond benchmark and method, a trial's value depends on (fingerprint part)."""
        return {}

    def search_signature(self) -> dict[str, str]:
        raise NotImplementedError

    def check_objective(self, objective) -> None:
        """Refuse objective settings this kind cannot honour."""

    def check_pruner(self, pruner) -> None:
        """Refuse a pruner this kind gives nothing to prune on."""

    def objective(self, definition, device: str = "cpu") -> Callable[[optuna.Trial], float]:
        """What a worker runs per trial; agents train on the torch `device`."""
        raise NotImplementedError

    def paper_params(self, definition) -> dict[str, Any]:
        raise NotImplementedError

    def trial_config(self, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        """Every setting a trial ran with, by the names of the run file's `config` (searched
        ones resolved from the trial's params, fixed ones, defaults)."""
        raise NotImplementedError

    def best_run_file(self, definition, trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
        raise NotImplementedError


def check_benchmark(name: Any) -> str:
    return schema.check_choice("benchmark", name, benchmark_names())


def make_test_case(benchmark: str, name: str, options: dict[str, Any]):
    """The benchmark's test case `name` with `options`; InputError for unknown names or options."""
    try:
        return get_benchmark(benchmark).test_case(name, **options)
    except InputError as exc:
        raise InputError(f"objective: {exc}") from None


def diverged(trial: optuna.Trial, reason: str, on_diverged: str) -> float:
    """Record why a run diverged; prune it, or return NaN (optuna fails the trial)."""
    trial.set_user_attr("diverged", reason)
    if on_diverged == "prune":
        raise optuna.TrialPruned(f"diverged: {reason}")
    return math.nan

