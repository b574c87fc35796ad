"""docs/deployment.md's Zenoh configs, one per role, loaded and opened: a rig peer publishes, the
host's router routes, a client at another site receives (loopback endpoints, multicast off)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import zenoh

from agent.bus import shm_usable
from tests.support import REPO, free_port, wait_for

ROLES = REPO / "config" / "zenoh"


def _load(name: str, **endpoints: list[str]) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(ROLES / name))
    for key, value in endpoints.items():  # the site's addresses replaced by loopback ones
        conf.insert_json5(f"{key}/endpoints", json.dumps(value))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not shm_usable():
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def test_every_role_config_loads_and_a_sample_crosses_the_router():
    for name, mode in (
        ("rig-peer.json5", "peer"),
        ("host-router.json5", "router"),
        ("site-client.json5", "client"),
    ):
        assert json.loads(zenoh.Config.from_file(str(ROLES / name)).get_json("mode")) == mode
    port = free_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(_load("host-router.json5", listen=[router_ep]))
    rig = zenoh.open(_load("rig-peer.json5", listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[router_ep]))
    site = zenoh.open(_load("site-client.json5", connect=[router_ep]))
    got: list[bytes] = []
    try:
        sub = site.declare_subscriber("phenorig/*/status", lambda s: got.append(s.payload.to_bytes()))
        pub = rig.declare_publisher("phenorig/station-a/status")
        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:  # routes take a moment to propagate
            pub.put(b'{"state": "idle"}')
            time.sleep(0.1)
        wait_for(lambda: got, 1, "the rig's status at the other site")
        assert got[0] == b'{"state": "idle"}'
        sub.undeclare()
    finally:
        for s in (site, rig, router):
            s.close()


def test_deployment_doc_names_each_config():
    text = (REPO / "docs" / "deployment.md").read_text()
    for path in sorted(Path(ROLES).glob("*.json5")):
        assert f"config/zenoh/{path.name}" in text
