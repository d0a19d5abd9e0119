"""One trip through the data: a worker process parses its study's stored definition once and
validates each configuration once, however many cells or trials it runs; a command that stores a
definition does not parse it back. Counted on the real code paths (the parsers and the schema's
validation wrapped with counters), training real (tiny) agents."""
from __future__ import annotations

import collections

import pytest
import yaml

from hpo.agents import schema, search
from hpo.studies import definition as definition_module
from hpo.studies import engine as study_engine
from hpo.studies import store
from hpo.sweeps import engine as sweep_engine

from helpers import LR_FLOOR, TINY_SWEEP_CONFIG, sweep_run_file, url_of


@pytest.fixture
def counted(monkeypatch):
    """Counts of full parses of a stored definition and of full validations of a config (a
    `schema.Config` already validated for the method comes back as it is and is not counted)."""
    counts = collections.Counter()
    parse, validate = definition_module.parse_definition, schema.validate

    def counting_parse(data):
        counts["parse"] += 1
        return parse(data)

    def counting_validate(config, method, algo="ddpg"):
        if not (isinstance(config, schema.Config) and (config.method, config.algo) == (method, algo)):
            counts["validate"] += 1
        return validate(config, method, algo)

    monkeypatch.setattr(definition_module, "parse_definition", counting_parse)
    monkeypatch.setattr(store, "parse_definition", counting_parse)
    monkeypatch.setattr(schema, "validate", counting_validate)
    monkeypatch.setattr(search, "validate", counting_validate)
    return counts


@pytest.mark.slow
def test_a_sweep_worker_parses_its_definition_once_for_all_its_cells(tmp_path, counted):
    url = url_of(tmp_path)
    sweep_engine.run(source=str(sweep_run_file(tmp_path)), methods=["sec-ddpg"], seeds="0-2", name="trip",
                     test_cases=["steady-state"], storage_url=url, root=tmp_path / "runs", create_only=True,
                     progress=False)
    assert counted["parse"] == 0                 # creating it stores the definition, reads nothing back
    assert counted["validate"] == 1              # the run file's config, once
    counted.clear()
    status = sweep_engine.serve("trip", storage_url=url)
    assert status.counts["sec-ddpg"]["done"] == 3
    assert counted == {"parse": 1, "validate": 1}, counted   # 3 cells: one parse, the variant's config once


@pytest.mark.slow
def test_a_study_worker_parses_its_definition_once(tmp_path, counted):
    url = url_of(tmp_path)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump({
        "benchmark": "grid", "method": "sec-ddpg", "budget_steps": 300, "trials": 2, "workers": 1,
        "search": ["learning_rate", "gamma"], "fixed": {**TINY_SWEEP_CONFIG, **LR_FLOOR},
        "objective": {"options": {"episodes": 1, "episode_steps": 100}, "seeds_per_trial": 2, "seed_pool": "0-9"}}))
    study_engine.launch(path, name="trip", storage_url=url, create_only=True)
    assert counted["parse"] == 1                 # the file, once; its status comes from the same object
    counted.clear()
    study_engine.serve(url, "trip")
    # the stored definition once (its fixed config validated with it), then each trial's sampled config
    assert counted == {"parse": 1, "validate": 1 + 2}, counted
