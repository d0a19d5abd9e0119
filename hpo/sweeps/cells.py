"""A sweep's units as values: a `Variant` (one configuration, per method its validated
hyperparameters) and a `Cell` (one agent: variant, method, seed, what it trains and its key).
A leaf: the sweep problem builds them, the cell objective trains them, and neither needs the other."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from hpo.agents import schema


@dataclass(frozen=True)
class Variant:
    """One configuration a sweep trains, per method its validated hyperparameters."""

    label: str                                   # "paper", a file stem, "trial17"
    configs: dict[str, dict[str, Any]]           # method -> validated config
    tuning_value: float | None = None            # the study trial's value (study:NAME sources)
    tuning_trial: int | None = None


@dataclass(frozen=True)
class Cell:
    """One agent of a sweep: variant label, method, seed, what it trains (`spec`) and its key."""

    variant: str
    method: str
    seed: int
    key: str
    spec: schema.RunSpec

    def attrs(self) -> dict[str, Any]:
        """What a trial stores of its cell (user attr "cell")."""
        return {"config": self.variant, "method": self.method, "seed": self.seed, "key": self.key}


def cell_key(spec: schema.RunSpec, seed: int) -> str:
    """What makes a cell: benchmark, method, algorithm, the resolved configuration, seed, steps."""
    text = json.dumps({"benchmark": spec.benchmark, "method": spec.method, "algo": spec.algo, "config": spec.config,
                       "seed": int(seed), "steps": spec.steps}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]
