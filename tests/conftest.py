import itertools
import os

import pytest

from helpers import CHROMIUM, install_chromium
from postgres_server import PostgresServer, Unavailable

# one torch/BLAS thread per test process: the suite runs on 2 cores
os.environ.setdefault("OMP_NUM_THREADS", "1")

@pytest.fixture
def sec_config():
    """make(**overrides) -> SecConfig with the schema's paper values (the schema holds the defaults)."""
    import dataclasses

    from envs.wrappers import SecConfig
    from hpo.agents.schema import paper_config

    paper = paper_config("grid", "sec-ddpg")

    def make(**overrides):
        values = {f.name: paper[f.name] for f in dataclasses.fields(SecConfig) if f.name in paper}
        return SecConfig(**{**values, **overrides})
    return make


@pytest.fixture(scope="session")
def postgres_server():
    """A throwaway PostgreSQL cluster for the session (tests/postgres_server.py); skips where none can be had."""
    try:
        server = PostgresServer.start()
    except Unavailable as exc:
        pytest.skip(f"PostgreSQL server unavailable: {exc}")
    yield server
    server.stop()
    server.remove()


_databases = itertools.count()


@pytest.fixture
def postgres_url(postgres_server):
    """The URL of a new empty database on the session's server, one per test."""
    return postgres_server.create_database(f"test_{next(_databases)}")


@pytest.fixture(scope="session")
def chromium():
    """/usr/bin/chromium, installed with apt-get where it is missing and the tests run as root."""
    if not CHROMIUM.exists():
        why = install_chromium()
        if why:
            pytest.skip(f"headless Chromium not available: {why}")
    return CHROMIUM
