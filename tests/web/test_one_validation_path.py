"""One validation path: the same mistake gets the same error type from the command router (the
daemon's own door, used by the scheduler), over Zenoh, and as the matching HTTP status."""

from __future__ import annotations

import pytest
import zenoh

from agent.bus import call, zenoh_config
from agent.errors import ArgumentError, BusError, CommandError, PhenoRigError, RunStateError
from agent.web.server import http_status

# (command, args, HTTP method, path, body, expected error type)
MISTAKES = [
    ("start", {"plan": "nope"}, "POST", "/api/runs", {"plan": "nope"}, CommandError),
    (
        "start",
        {"plan": "sweep", "params": {"views": 0}},
        "POST",
        "/api/runs",
        {"plan": "sweep", "params": {"views": 0}},
        ArgumentError,
    ),
    (
        "start",
        {"plan": "sweep", "params": {"turntable": "cam0"}},
        "POST",
        "/api/runs",
        {"plan": "sweep", "params": {"turntable": "cam0"}},
        CommandError,
    ),
    (
        "schedule",
        {"name": "nope", "active": True},
        "PUT",
        "/api/schedules/nope",
        {"active": True},
        CommandError,
    ),
    (
        "move",
        {"device": "cam0", "angle_deg": 5.0},
        "POST",
        "/api/devices/cam0/move",
        {"angle_deg": 5.0},
        CommandError,
    ),
    (
        "move",
        {"device": "gantry", "angle_deg": 5.0},
        "POST",
        "/api/devices/gantry/move",
        {"angle_deg": 5.0},
        CommandError,
    ),
    ("home", {"device": "strobe"}, "POST", "/api/devices/strobe/home", None, CommandError),
    ("resume", {}, "POST", "/api/run/resume", None, RunStateError),
]


def _router_error(agent, command, args) -> type[PhenoRigError]:
    with pytest.raises(PhenoRigError) as err:
        agent.router(command, args)
    return type(err.value)


@pytest.mark.parametrize(("command", "args", "method", "path", "body", "expected"), MISTAKES)
def test_the_same_mistake_gets_the_same_answer_at_every_door(
    idle, client, command, args, method, path, body, expected
):
    assert _router_error(idle, command, args) is expected
    reply = client.request(method, path, json=body)
    assert reply.status_code == http_status(expected()), reply.text
    endpoint = idle.config.zenoh.listen[0]
    session = zenoh.open(zenoh_config("peer", connect=[endpoint]))
    try:
        with pytest.raises(BusError, match=expected.__name__):
            call(session, idle.keys, command, args)
    finally:
        session.close()


def test_an_unknown_run_id_is_a_bad_argument(idle):
    """(With no run at all, run_info is a RunStateError, as pause and resume are.)"""
    with pytest.raises(CommandError, match="unknown run 'nope'"):
        idle.router("run_info", {"run_id": "nope"})


def test_a_scheduled_start_goes_through_the_router(idle, monkeypatch):
    """The scheduler's door is the router too: a slot whose plan is gone is refused like a typo."""
    seen = []
    real = idle.router.execute
    monkeypatch.setattr(idle.router, "execute", lambda c, a: seen.append(c) or real(c, a))
    with pytest.raises(CommandError, match="no plan named 'gone'"):
        idle._start_scheduled("gone", {})
    assert seen == ["start"]
