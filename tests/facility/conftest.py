from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import pytest

from tests.facility.pg_server import PostgresServer, find_binaries

_names = itertools.count()


@pytest.fixture(scope="session")
def postgres_server():
    """One throwaway PostgreSQL server for the session (a temp folder, a unix socket, no TCP port)."""
    bindir, why = find_binaries()
    if bindir is None:
        pytest.skip(f"no PostgreSQL server for the catalogue tests: {why}")
    root = Path(tempfile.mkdtemp(prefix="phenorig-pg-"))
    root.chmod(0o755)
    server = PostgresServer(root, bindir)
    server.start()
    yield server
    server.stop()


@pytest.fixture
def postgres_url(postgres_server) -> str:
    """A fresh database on the session's server."""
    return postgres_server.create_database(f"catalogue_{next(_names)}")
