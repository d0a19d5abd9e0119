"""Where a sweep's variants come from (`sweep run --config SOURCE`): `paper` (the paper's
configuration, per method), a run file (its configuration for its method; another method keeps
the fields it has, SEC-only ones at the paper's values), or `study:NAME[#K]` (the K best trials
of an agent study, re-trained on the sweep's seeds; the seeds the study tuned on come along, so
the sweep can refuse them as test seeds), or several studies joined by `+`
(`study:A#3+study:B#3`: the K best trials of each, each variant for its own study's method, e.g. an
SEC-DDPG and a DDPG study tuned with the same budget, re-validated side by side). A study's variant
is labelled `NAME.trialN`, so every figure and table names the study and the trial."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs.errors import InputError
from hpo.agents import schema
from hpo.agents.runfile import read_run_file
from hpo.execution import lease, storage
from hpo.studies.agent_problem import AgentProblem
from hpo.studies.results import ranked_trials
from hpo.studies.store import SEED_POOL_ATTR, open_study
from hpo.sweeps.cells import Variant


@dataclass(frozen=True)
class VariantSource:
    """What a sweep's `source` resolved to."""

    variants: tuple[Variant, ...]
    benchmark: str | None = None       # the source's own benchmark and budget, where it has them
    steps: int | None = None
    algo: str = "ddpg"
    methods: tuple[str, ...] = ()      # the source's own method(s)
    tuning_seeds: tuple[int, ...] = ()


def file_label(path: str | Path) -> str:
    """A run file's variant label, safe as a folder name: its stem in letters, digits, '-', '_' and
    '.', without leading dots ('...yaml' once gave '..', and its cells landed outside --root)."""
    label = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(path).stem).lstrip(".")[:100]
    return label or "run"


def for_method(config: dict[str, Any], method: str, algo: str) -> schema.Config:
    """`config` as a config of `method`: the fields that exist for it (the rest keep the schema's values).
    A config already validated for `method` is returned as it is."""
    if isinstance(config, schema.Config) and (config.method, config.algo) == (method, algo):
        return config
    names = {f.name for f in schema.fields_for(method, algo)}
    return schema.validate({k: v for k, v in config.items() if k in names}, method, algo)


def resolve_variants(source: str, benchmark: str | None, methods: list[str], storage_url: str | None) -> VariantSource:
    """The variants of `source` (module docstring) for `methods` (empty: the source's own)."""
    if source == "paper":
        return VariantSource((Variant("paper", {m: schema.paper_config(benchmark or "grid", m)
                                                for m in methods or schema.METHODS}),))
    if source.startswith("study:"):
        parts = [_from_study(part[len("study:"):], methods, storage_url) for part in source.split("+")]
        return parts[0] if len(parts) == 1 else _joined(source, parts)
    spec = read_run_file(source)
    configs = {m: for_method(spec.config, m, spec.algo) for m in methods or [spec.method]}
    return VariantSource((Variant(file_label(source), configs),), spec.benchmark, spec.steps, spec.algo,
                         (spec.method,))


def _joined(source: str, parts: list[VariantSource]) -> VariantSource:
    """The variants of several studies as one source; they must train one benchmark, budget and algorithm."""
    for key in ("benchmark", "steps", "algo"):
        values = {getattr(part, key) for part in parts}
        if len(values) > 1:
            raise InputError(f"--config {source}: the studies differ in {key} ({', '.join(map(str, sorted(values)))}); "
                             "a sweep re-validates them on one benchmark, budget and algorithm")
    labels = [variant.label for part in parts for variant in part.variants]
    if len(set(labels)) < len(labels):
        raise InputError(f"--config {source}: a study is named twice")
    return VariantSource(tuple(v for part in parts for v in part.variants), parts[0].benchmark, parts[0].steps,
                         parts[0].algo, tuple(dict.fromkeys(m for part in parts for m in part.methods)),
                         tuple(sorted({s for part in parts for s in part.tuning_seeds})))


def _drawn_as(trial) -> int:
    """The number a trial's configuration was drawn as: a retry of a killed trial is that trial's."""
    original = lease.retried_from(trial)
    return trial.number if original is None else original


def _from_study(text: str, methods: list[str], storage_url: str | None) -> VariantSource:
    if not text.startswith("study:") and "study:" in text:
        raise InputError(f"--config study:{text}: join studies with +, e.g. study:A#3+study:B#3")
    name, sep, top = text.partition("#")
    k = int(top) if top.isascii() and top.isdigit() and int(top) >= 1 else None
    if sep and k is None:   # 'NAME#', 'NAME#0', 'NAME#３' (int() reads full-width digits)
        raise InputError(f"--config study:{text}: expected study:NAME or study:NAME#K with K >= 1")
    url = storage.resolve_url(storage_url)
    if not storage.study_exists(url, name):
        raise InputError(f"--config study:{name}: no study named {name!r} in {storage.display_url(url)}")
    study, definition = open_study(url, name, read_only=True)
    problem = definition.problem
    if not isinstance(problem, AgentProblem):
        raise InputError(f"--config study:{name}: a {definition.method} study has no agent configuration to sweep")
    complete = ranked_trials(study, definition)
    if not complete:
        raise InputError(f"--config study:{name}: the study has no complete trial yet")
    chosen = complete[:k or 1]
    variants = tuple(Variant(f"{name}.trial{_drawn_as(t)}", {m: for_method(problem.trial_config(t), m, problem.algo)
                                                            for m in methods or [problem.method]},
                             t.values[0], t.number) for t in chosen)
    # the seeds the trials used and the whole pool they drew from (a resumed study draws more)
    used = {int(s) for t in study.get_trials(deepcopy=False)
            for s in t.user_attrs.get("seeds", [t.user_attrs["seed"]] if "seed" in t.user_attrs else [])}
    pool = study.user_attrs.get(SEED_POOL_ATTR)
    tuning = sorted(used | (set(range(pool["low"], pool["high"] + 1)) if pool else set()))
    return VariantSource(variants, definition.benchmark, problem.budget_steps, problem.algo, (problem.method,),
                         tuple(tuning))
