"""A study as stored: opening it (with its lease's heartbeat, sampler and pruner) together with
its stored definition, and storing a definition with its fingerprint and provenance. Engine,
results and sweeps open studies only through here."""
from __future__ import annotations

import dataclasses

import optuna

from envs.errors import InputError
from hpo.common.provenance import provenance
from hpo.execution import storage
from hpo.studies.definition import StudyDefinition, parse_definition
from hpo.studies.fingerprint import fingerprint, fingerprint_parts
from hpo.studies.samplers import make_pruner, make_sampler

OVERRIDES_ATTR = "overrides"       # study user attr: {"trials": n, "workers": n} set on the command line
SEED_POOL_ATTR = "seed_pool"       # study user attr: {"low": a, "high": b}, the trials' seed pool


def open_study(url: str, name: str, *, sampler: bool = False, read_only: bool = False,
               definition: StudyDefinition | None = None) -> tuple[optuna.Study, StudyDefinition]:
    """The study, on a storage with its lease's heartbeat, and its stored definition (parsed here,
    unless the caller passes the `definition` it has just stored)."""
    if definition is None:
        study = storage.load_study(storage.open_storage(url, read_only=read_only), name)
        if "definition" not in study.user_attrs:
            raise InputError(f"study {name!r} was not made by `sec-hpo study launch` (no stored definition)")
        definition = parse_definition(study.user_attrs["definition"])
    sampler = make_sampler(definition.sampler, definition.seed) if sampler else None
    opened = storage.open_storage(url, read_only=read_only, **definition.lease.storage_options())
    return storage.load_study(opened, name, sampler=sampler, pruner=make_pruner(definition)), definition


def store_definition(study: optuna.Study, definition: StudyDefinition, source: str | None,
                      overrides: dict[str, int]) -> None:
    study.set_user_attr("definition", definition.to_dict())
    if not definition.problem.queued_only:
        # the tuning seeds, where sweeps look for them (hpo.sweeps refuses them as test seeds)
        study.set_user_attr(SEED_POOL_ATTR, dataclasses.asdict(definition.objective.seed_pool))
    study.set_user_attr("fingerprint", fingerprint(definition))
    study.set_user_attr("fingerprint_parts", fingerprint_parts(definition))
    study.set_user_attr("source", source)
    study.set_user_attr("provenance", provenance())
    study.set_user_attr(OVERRIDES_ATTR, overrides)
