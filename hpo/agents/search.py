"""The Optuna search space of the hyperparameter table (hpo.agents.schema): what a trial samples,
and back from a trial's params to a config.

Optuna samplers need fixed distributions, so the two fields whose bounds depend on another field
are searched through derived parameters: the decay end as a fraction of the steps left after the
start (`lr_decay_duration`), and the final learning rate as a ratio to alpha (`final_lr_ratio`;
its range reaches 1e-12 for the largest alpha).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from envs.errors import InputError
from hpo.agents.schema import FIELDS, field_for, fields_for, paper_config, validate


@dataclass(frozen=True)
class DerivedParam:
    """Search parameter `name` in [low, high] standing in for `field`: field = combine(value, base)."""

    name: str
    field: str
    base: str
    low: float
    high: float
    log: bool
    combine: Callable[[float, float], float]


_FINAL_LR = FIELDS["final_learning_rate"]
DERIVED = {d.name: d for d in (
    DerivedParam("lr_decay_duration", "lr_decay_end", "lr_decay_start", 0.0, 1.0, False,
                 lambda duration, start: start + duration * (1.0 - start)),
    DerivedParam("final_lr_ratio", "final_learning_rate", "learning_rate",
                 _FINAL_LR.low / FIELDS["learning_rate"].high, 1.0, True,
                 lambda ratio, alpha: max(_FINAL_LR.low, ratio * alpha)),
)}
_DERIVED_BY_FIELD = {d.field: d for d in DERIVED.values()}


def search_fields(method: str, algo: str = "ddpg") -> list[str]:
    """The paper's search space for `method`: every table row that exists for it."""
    return [f.name for f in fields_for(method, algo) if f.in_paper]


def suggest(trial, method: str, searched: list[str] | None = None, fixed: dict[str, Any] | None = None,
            algo: str = "ddpg") -> dict[str, Any]:
    """Ask an Optuna trial for each searched field and return the validated config.

    `searched` defaults to the paper's search space; `fixed` sets other fields (the rest keep
    their defaults). lr_decay_end and final_learning_rate appear in `trial.params` as
    lr_decay_duration and final_lr_ratio (`config_from_params` maps params back to a config).
    """
    fixed = dict(fixed or {})
    searched = search_fields(method, algo) if searched is None else list(searched)
    params = {}
    for name in searched:
        f = field_for(name, method, algo)
        if name in fixed:
            raise InputError(f"{name} is both searched and fixed")
        if name in _DERIVED_BY_FIELD:
            d = _DERIVED_BY_FIELD[name]
            params[d.name] = trial.suggest_float(d.name, d.low, d.high, log=d.log)
        elif f.kind == "categorical":
            params[name] = trial.suggest_categorical(name, list(f.choices))
        elif f.kind == "int":
            params[name] = trial.suggest_int(name, int(f.low), int(f.high), log=f.log)
        else:
            params[name] = trial.suggest_float(name, f.low, f.high, log=f.log)
    return config_from_params(params, method, fixed, algo)


def config_from_params(params: dict[str, Any], method: str, fixed: dict[str, Any] | None = None,
                       algo: str = "ddpg") -> dict[str, Any]:
    """The validated config of a trial's `params` (as `suggest` named them) plus `fixed`."""
    config = {**(fixed or {}), **{k: v for k, v in params.items() if k not in DERIVED}}
    for name, value in params.items():
        if name in DERIVED:
            d = DERIVED[name]
            base = FIELDS[d.base].check(config.get(d.base, FIELDS[d.base].default))
            config[d.field] = d.combine(float(value), base)
    return validate(config, method, algo)


def paper_params(benchmark: str, method: str, searched: list[str], algo: str = "ddpg") -> dict[str, Any]:
    """The paper's configuration as the params a trial searching `searched` would have."""
    config = paper_config(benchmark, method, algo)
    params = {}
    for name in searched:
        if name in _DERIVED_BY_FIELD:
            d = _DERIVED_BY_FIELD[name]
            params[d.name] = _invert(d, config[d.field], config[d.base])
        else:
            params[name] = config[name]
    return params


def _invert(param: DerivedParam, target: float, base: float) -> float:
    """The search value v with param.combine(v, base) = target (combine rises with v): bisection."""
    low, high = param.low, param.high
    for _ in range(200):
        middle = math.sqrt(low * high) if param.log else 0.5 * (low + high)
        if param.combine(middle, base) < target:
            low = middle
        else:
            high = middle
    return high
