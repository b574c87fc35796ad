from __future__ import annotations

import itertools
import logging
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


@pytest.fixture(scope="session")
def dask_client():
    """One real Dask LocalCluster of 2 worker processes for the facility's tests (its start-up, a few
    seconds, paid once); a coordinator under test must not close it."""
    from distributed import Client

    from host.facility.serve import local_cluster

    cluster = local_cluster(2, logging.ERROR)
    client = Client(cluster, timeout=120)
    yield client
    client.close()
    cluster.close()


class SharedClient:
    """Stands in for the session's client when a coordinator closes: the cluster outlives it."""

    def __init__(self, client):
        self.client = client

    def close(self):
        pass
