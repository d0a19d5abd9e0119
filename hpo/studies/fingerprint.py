"""A study's fingerprint: what its trials' values depend on (problem, search space, fixed values,
objective), hashed, so `resume` refuses a changed definition and says what changed."""
from __future__ import annotations

import hashlib
import json
from typing import Any

from hpo.studies.definition import StudyDefinition, objective_dict


def fingerprint_parts(definition: StudyDefinition) -> dict[str, Any]:
    """What a trial's value depends on; sampler, pruner, budget, workers and lease may change."""
    d = definition
    return {"problem": {"benchmark": d.benchmark, "method": d.method, **d.problem.problem_signature()},
            "search space": d.problem.search_signature(),
            "fixed values": d.problem.fixed,
            "objective": [objective_dict(o) for o in d.objectives]}


def fingerprint(definition: StudyDefinition) -> str:
    text = json.dumps(fingerprint_parts(definition), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def describe_changes(before: dict[str, Any], after: dict[str, Any]) -> str:
    """'search space (+gamma, -tau, voltage_ki [1, 500] -> [1, 2000])' and the like."""
    changed = []
    for part in after:
        old, new = before.get(part, {}), after[part]
        if old == new:
            continue
        if part == "search space":
            details = [f"+{k}" for k in new if k not in old] + [f"-{k}" for k in old if k not in new]
            details += [f"{k} {old[k]} -> {new[k]}" for k in new if k in old and old[k] != new[k]]
            changed.append(f"search space ({', '.join(details)})")
        else:
            keys = sorted({k for k in {*old, *new} if old.get(k) != new.get(k)})
            changed.append(f"{part} ({', '.join(keys)})")
    return "; ".join(changed)
