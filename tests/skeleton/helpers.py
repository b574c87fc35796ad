"""The skeleton tests use the shared helpers."""

from tests.support import REPO, free_port, sim_rig_toml, spawn, wait_for  # noqa: F401
