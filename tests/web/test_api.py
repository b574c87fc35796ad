"""The HTTP API against the real server on loopback: authentication, validation, every command."""

from __future__ import annotations

import json
import os
import stat
import time

import httpx
import pytest
import zenoh

from agent.bus import call, zenoh_config
from agent.errors import (
    BusError,
    CommandError,
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    LimitError,
    RunStateError,
    SpoolFull,
)
from agent.web.auth import COOKIE, RateLimiter, load_or_create_token
from agent.web.server import http_status

from .conftest import wait_until

OPEN_PATHS = {"/api/health", "/api/pair"}


def concrete(path: str) -> str:
    return (
        path.replace("{camera}", "cam0")
        .replace("{device}", "turntable")
        .replace("{run_id}", "x")
        .replace("{thumb_id}", "1")
    )


# -- authentication ------------------------------------------------------------------------------
def test_health_is_open_and_everything_else_needs_the_token(web, anon):
    assert anon.get("/api/health").json() == {"ok": True, "rig": "webtest"}
    schema = httpx.get(web.url + "/api/openapi.json", headers={"Authorization": f"Bearer {web.token}"}).json()
    checked = 0
    for path, ops in schema["paths"].items():
        if path in OPEN_PATHS:
            continue
        for method in ops:
            for headers in ({}, {"Authorization": "Bearer wrong-token"}, {"Authorization": "Basic abc"}):
                r = anon.request(method.upper(), concrete(path), headers=headers, json={})
                assert r.status_code == 401, (method, path, headers, r.text)
                assert "pairing link" in r.json()["message"]
                checked += 1
    assert checked > 40
    for path in ("/", "/static/app.js", "/api/docs"):
        assert anon.get(path).status_code == 401


def test_openapi_schema_is_served_with_the_limits(web, anon):
    assert anon.get("/api/openapi.json").status_code == 401
    schema = httpx.get(web.url + "/api/openapi.json", headers={"Authorization": f"Bearer {web.token}"}).json()
    settings = schema["components"]["schemas"]["CameraSettingsValues"]["properties"]["exposure_us"]
    limits = settings["anyOf"][0]
    assert limits["minimum"] == 1 and limits["maximum"] == 1_000_000
    assert "/api/cameras/{camera}/settings" in schema["paths"]


def test_pairing_sets_a_cookie_that_authenticates(web, anon):
    assert anon.post("/api/pair", json={"token": "not-the-token"}).status_code == 401
    assert anon.post("/api/pair", json={}).status_code == 422
    r = anon.post("/api/pair", json={"token": web.token})
    assert r.status_code == 200
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert anon.cookies.get(COOKIE) == web.token
    assert anon.get("/api/status").status_code == 200
    assert anon.get("/").status_code == 200 and "PhenoRig" in anon.get("/").text
    assert anon.get("/static/app.js").status_code == 200
    assert anon.get("/pair").status_code == 200  # the pairing page itself holds no secret


def test_pairing_attempts_are_rate_limited(web, anon):
    saved = web.pair_limit
    web.pair_limit = RateLimiter(6, burst=2)
    try:
        codes = [anon.post("/api/pair", json={"token": f"guess{i}"}).status_code for i in range(4)]
        assert codes[:2] == [401, 401] and codes[2:] == [429, 429]
    finally:
        web.pair_limit = saved


def test_cors_is_closed_and_cross_site_writes_refused(client):
    r = client.options(
        "/api/status", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"}
    )
    assert "access-control-allow-origin" not in r.headers
    r = client.get("/api/status", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    r = client.put("/api/cameras/cam0/settings", json={"gain": 2}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "cross-origin" in r.json()["message"]


def test_oversized_and_unsized_bodies_are_refused(client):
    r = client.post(
        "/api/runs", content=b"{" + b" " * 70_000 + b"}", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413 and "over" in r.json()["message"]

    def chunks():
        yield b'{"plan": "sweep"}'

    r = client.post("/api/runs", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 411


def test_security_headers(client):
    r = client.get("/api/status")
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert r.headers["x-frame-options"] == "DENY" and r.headers["referrer-policy"] == "no-referrer"


def test_token_file_is_private_and_kept(tmp_path):
    path = tmp_path / "sub" / "rig.web-token"
    token, created = load_or_create_token(path)
    assert created and len(token) >= 32
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    again, created_again = load_or_create_token(path)
    assert again == token and not created_again
    other, _ = load_or_create_token(tmp_path / "other")
    assert other != token


# -- validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "body, where",
    [
        ({"exposure_us": 0}, "exposure_us"),
        ({"exposure_us": 2_000_000}, "exposure_us"),
        ({"exposure_us": "bright"}, "exposure_us"),
        ({"gain": -1}, "gain"),
        ({"white_balance_k": 50}, "white_balance_k"),
        ({"shutter": 5}, "unknown argument"),
        ({"preset": "8k"}, "preset"),
        ({"preset": "vga", "width": 640, "height": 480}, "preset or width"),
        ({"width": 640}, "width and height together"),
    ],
)
def test_camera_settings_out_of_range_are_refused_before_the_camera(rig_agent, client, body, where):
    before = rig_agent.devices["cam0"].settings()
    r = client.put("/api/cameras/cam0/settings", json=body)
    assert r.status_code == 422, r.text
    assert where in r.json()["message"]
    assert rig_agent.devices["cam0"].settings() == before


def test_camera_refusal_is_a_clear_4xx(rig_agent, client):
    # the sim camera's own range (its Options model) is 1..16: refused before the driver, as a limit
    r = client.put("/api/cameras/cam0/settings", json={"gain": 0.5})
    assert r.status_code == 422 and "gain" in r.json()["message"] and r.json()["device"] == "cam0"
    r = client.put("/api/cameras/cam0/settings", json={"white_balance_k": 1500})  # sim range 2000..10000
    assert r.status_code == 422 and "2000..10000" in r.json()["message"]
    r = client.put("/api/cameras/cam0/settings", json={"preset": "full_hd"})
    assert r.status_code == 400 and "resolution" in r.json()["message"]
    assert client.put("/api/cameras/nope/settings", json={"gain": 2}).status_code == 400
    assert client.put("/api/cameras/turntable/settings", json={"gain": 2}).status_code == 400
    assert client.get("/api/cameras/bad%20name/settings").status_code == 422


@pytest.mark.parametrize(
    "device, body, status, words",
    [
        ("turntable", {"angle_deg": 5000}, 422, "angle_deg"),
        ("turntable", {"x": 10}, 400, "angle_deg only"),
        ("turntable", {}, 400, "angle_deg only"),
        ("turntable", {"angle_deg": 10, "speed": 3}, 422, "unknown argument"),
        ("cam0", {"angle_deg": 10}, 400, "not a turntable or stage"),
        ("ghost", {"angle_deg": 10}, 400, "no device named"),
    ],
)
def test_motion_validation(idle, client, device, body, status, words):
    before = idle.devices["turntable"].angle()
    r = client.post(f"/api/devices/{device}/move", json=body)
    assert r.status_code == status, r.text
    assert words in r.json()["message"]
    assert idle.devices["turntable"].angle() == before


def test_plan_validation(idle, client):
    cases = [
        ({"plan": "nope"}, 400, "no plan named"),
        ({"plan": "sweep", "params": {"views": 0}}, 422, "views"),  # a bad argument, as over Zenoh
        ({"plan": "sweep", "params": {"colour": 1}}, 422, "unknown parameter"),
        ({"plan": "sweep", "params": {"cameras": ["turntable"]}}, 400, "not a camera"),
        ({"plan": "sweep", "params": {"cameras": ["ghost"]}}, 400, "no device named"),
        ({"plan": "sweep", "params": {"kind": "stream"}}, 400, "kind cannot change"),
        ({"plan": "sweep", "params": {"views": 3600, "passes": 16}}, 400, "at most"),
    ]
    for body, status, words in cases:
        r = client.post("/api/runs", json=body)
        assert r.status_code == status, (body, r.text)
        assert words in r.json()["message"], (body, r.text)
    assert client.post("/api/runs", json={"plan": ""}).status_code == 422
    assert (
        client.post(
            "/api/runs", content=b"{not json", headers={"Content-Type": "application/json"}
        ).status_code
        == 422
    )
    assert not idle.engine.busy()


# -- every command -------------------------------------------------------------------------------
def test_status_plans_cameras_and_events(idle, client):
    st = client.get("/api/status").json()
    assert st["rig"] == "webtest" and set(st["devices"]) == {"turntable", "cam0", "strobe", "gantry"}
    assert set(client.get("/api/plans").json()) == {"sweep", "slow"}
    cams = client.get("/api/cameras").json()
    assert list(cams) == ["cam0"] and cams["cam0"]["width"] == 320
    assert isinstance(client.get("/api/events/recent", params={"limit": 5}).json(), list)
    assert client.get("/api/events/recent", params={"limit": 0}).status_code == 422


def test_camera_settings_apply_and_read_back(idle, client):
    r = client.put(
        "/api/cameras/cam0/settings",
        json={"exposure_us": 4000, "gain": 2.0, "white_balance_k": 4200, "auto_exposure": False},
    )
    assert r.status_code == 200
    assert r.json()["exposure_us"] == 4000 and r.json()["gain"] == 2.0 and r.json()["white_balance_k"] == 4200
    assert client.get("/api/cameras/cam0/settings").json()["exposure_us"] == 4000
    assert idle.devices["cam0"].settings().gain == 2.0
    client.put(
        "/api/cameras/cam0/settings", json={"exposure_us": 10000, "gain": 1.0, "white_balance_k": 5500}
    )


def test_trigger_previews_without_recording(idle, client):
    spool_before = len(idle.spool)
    r = client.post("/api/trigger", json={"cameras": ["cam0"]})
    assert r.status_code == 200 and r.json()["cam0"]["streams"] == ["color"]
    assert client.post("/api/trigger").status_code == 200  # no body: every camera
    assert client.post("/api/trigger", json={"cameras": ["cam0", "ghost"]}).status_code == 400
    assert len(idle.spool) == spool_before
    wait_until(lambda: client.get("/api/cameras/cam0/latest.jpg").status_code == 200)
    jpeg = client.get("/api/cameras/cam0/latest.jpg")
    assert jpeg.headers["content-type"] == "image/jpeg" and jpeg.content[:2] == b"\xff\xd8"


def test_move_and_home_the_turntable(idle, client):
    r = client.post("/api/devices/turntable/move", json={"angle_deg": 90})
    assert r.status_code == 200 and r.json()["turntable_deg"] == pytest.approx(90)
    r = client.post("/api/devices/turntable/move", json={"angle_deg": 30, "relative": True})
    assert r.json()["turntable_deg"] == pytest.approx(120)
    r = client.post("/api/devices/turntable/home")
    assert r.status_code == 200 and r.json()["turntable_deg"] == pytest.approx(0)
    assert client.post("/api/devices/cam0/home").status_code == 400


def test_jog_and_home_the_gantry_within_its_travel(idle, client):
    r = client.post("/api/devices/gantry/move", json={"x": 10, "relative": True})
    assert r.status_code == 200 and r.json()["x_mm"] == pytest.approx(10)
    r = client.post("/api/devices/gantry/move", json={"y": 20, "z": 5})
    assert (r.json()["x_mm"], r.json()["y_mm"], r.json()["z_mm"]) == pytest.approx((10, 20, 5))
    r = client.post("/api/devices/gantry/move", json={"x": 600})
    assert r.status_code == 422, r.text
    assert (
        r.json()["error"] == "LimitError"
        and r.json()["device"] == "gantry"
        and "0..500" in r.json()["message"]
    )
    assert idle.devices["gantry"].position() == pytest.approx((10, 20, 5))  # nothing moved
    assert client.post("/api/devices/gantry/move", json={"angle_deg": 5}).status_code == 400
    assert client.post("/api/devices/gantry/move", json={"relative": True}).status_code == 400
    r = client.post("/api/devices/gantry/home")
    assert r.status_code == 200 and r.json()["x_mm"] == 0 and r.json()["confirmed"] is True


def test_motion_and_trigger_are_rate_limited(web, idle, client):
    saved = web.motion_limit, web.trigger_limit
    web.motion_limit, web.trigger_limit = RateLimiter(60, burst=2), RateLimiter(60, burst=1)
    try:
        codes = [
            client.post("/api/devices/turntable/move", json={"angle_deg": 10, "relative": True}).status_code
            for _ in range(3)
        ]
        assert codes == [200, 200, 429]
        r = client.post("/api/devices/turntable/home")
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert [client.post("/api/trigger").status_code for _ in range(2)] == [200, 429]
        assert client.get("/api/status").status_code == 200  # reading is not limited
    finally:
        web.motion_limit, web.trigger_limit = saved
    client.post("/api/devices/turntable/home")


def test_run_start_completes_and_reports(idle, client):
    r = client.post("/api/runs", json={"plan": "sweep", "params": {"views": 6}})
    assert r.status_code == 200, r.text
    run_id = r.json()["run_id"]
    assert r.json()["steps"] == 6
    wait_until(lambda: client.get("/api/status").json()["run"]["state"] == "completed", timeout=20)
    run = client.get("/api/status").json()["run"]
    assert run["percent"] == 100.0 and run["frames_sent"] == 6
    info = client.get(f"/api/runs/{run_id}").json()
    assert info["expected_frames"] == 6 and info["state"] == "completed"
    assert client.get("/api/runs/current").json()["run_id"] == run_id
    assert client.get("/api/runs/no-such-run").status_code == 404
    frames = client.get("/api/frames").json()
    assert frames["last"]["cam0"]["run_id"] == run_id and frames["last"]["cam0"]["step"] == 5
    thumb = frames["thumbnails"][0]
    assert client.get(thumb["url"]).content[:2] == b"\xff\xd8"
    assert client.get("/api/thumbnails/999999999.jpg").status_code == 404
    assert client.post("/api/resend", json={"run_id": run_id}).json()["resent"] == 6  # no host acked them


def test_pause_resume_abort_and_conflicts(idle, client):
    assert client.post("/api/runs", json={"plan": "slow"}).status_code == 200
    assert client.post("/api/runs", json={"plan": "sweep"}).status_code == 409
    assert client.post("/api/devices/turntable/move", json={"angle_deg": 10}).status_code == 409
    assert client.post("/api/trigger").status_code == 409
    assert client.post("/api/run/resume").status_code == 409
    assert client.post("/api/run/pause").json()["state"] in ("pausing", "paused")
    wait_until(lambda: client.get("/api/status").json()["run"]["state"] == "paused")
    step = client.get("/api/status").json()["run"]["step"]
    assert client.post("/api/run/pause").status_code == 409
    assert client.post("/api/run/resume").json()["state"] == "running"
    wait_until(lambda: client.get("/api/status").json()["run"]["step"] > step)
    r = client.post("/api/run/abort", json={"reason": "test abort"})
    assert r.status_code == 200 and r.json()["state"] == "aborting"
    wait_until(lambda: client.get("/api/status").json()["run"]["state"] == "aborted")
    assert client.post("/api/run/abort").status_code == 409
    assert client.post("/api/run/abort", json={"reason": "x" * 500}).status_code == 422


def test_event_stream_pushes_status_and_run_events(idle, web):
    headers = {"Authorization": f"Bearer {web.token}"}
    seen: dict[str, list] = {"status": [], "event": [], "frame": []}
    with (
        httpx.Client(base_url=web.url, headers=headers, timeout=20) as c,
        c.stream("GET", "/api/events") as s,
    ):
        assert s.headers["content-type"].startswith("text/event-stream")
        # Headers go out before the stream's generator subscribes to the hub; its first status says
        # it has. A run started earlier could finish unseen (the page then learns it from status).
        started = False
        deadline = time.monotonic() + 60  # the stream never ends by itself: fail, do not hang
        kind = None
        for line in s.iter_lines():
            assert time.monotonic() < deadline, f"run not seen to its end in 60 s: {seen['event']}"
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: ") and kind:
                seen[kind].append(json.loads(line[6:]))
                if kind == "status" and not started:
                    c.post("/api/runs", json={"plan": "sweep", "params": {"views": 30}})
                    started = True
                run_frames = [f for f in seen["frame"] if f["source"] == "run"]
                if (
                    any(e.get("to") == "completed" for e in seen["event"])
                    and run_frames
                    and run_frames[-1]["step"] == 29
                ):
                    break
    assert seen["status"][0]["rig"] == "webtest"
    assert [e["to"] for e in seen["event"] if e["type"] == "state"] == ["running", "completed"]
    steps = [f["step"] for f in seen["frame"] if f["source"] == "run"]
    # frames and steps are coalesced (at most 5/s each), the newest always arrives
    assert steps == sorted(steps) and steps[-1] == 29 and len(steps) < 30
    step_events = [e["step"] for e in seen["event"] if e["type"] == "step"]
    assert step_events == sorted(step_events) and step_events[-1] == 29 and len(step_events) < 30


def test_mjpeg_preview_streams_changing_pictures_while_idle(idle, web):
    headers = {"Authorization": f"Bearer {web.token}"}
    with httpx.Client(base_url=web.url, headers=headers, timeout=20) as c:
        assert c.get("/api/cameras/ghost/preview.mjpg").status_code == 400
        ids, pictures = [], []
        with c.stream("GET", "/api/cameras/cam0/preview.mjpg") as s:
            assert s.headers["content-type"] == "multipart/x-mixed-replace; boundary=frame"
            buf = b""
            for chunk in s.iter_bytes():
                buf += chunk
                while b"\r\n\r\n" in buf:
                    head, rest = buf.split(b"\r\n\r\n", 1)
                    fields = dict(line.split(": ", 1) for line in head.decode().split("\r\n")[1:])
                    n = int(fields["Content-Length"])
                    if len(rest) < n + 2:
                        break
                    ids.append(int(fields["X-Picture-Id"]))
                    pictures.append(rest[:n])
                    buf = rest[n + 2 :]
                if len(ids) >= 4:
                    break
    assert ids == sorted(ids) and len(set(ids)) == 4
    assert all(p[:2] == b"\xff\xd8" for p in pictures)
    assert len(set(pictures)) == 4  # the sim camera's noise makes every frame differ
    wait_until(lambda: not web.hub.watched())  # the viewer left: idle grabbing stops
    grabs = web.hub.idle_grabs
    time.sleep(0.5)
    assert web.hub.idle_grabs == grabs


# -- the Zenoh path shares the same commands -----------------------------------------------------
def test_zenoh_queryables_use_the_same_command_layer(idle):
    endpoint = idle.config.zenoh.listen[0]
    session = zenoh.open(zenoh_config("peer", connect=[endpoint]))
    try:
        assert call(session, idle.keys, "status")["rig"] == "webtest"
        with pytest.raises(BusError, match="exposure_us"):
            call(session, idle.keys, "camera_settings", {"camera": "cam0", "exposure_us": -1})
        with pytest.raises(BusError, match="RunStateError"):
            call(session, idle.keys, "pause")
        assert len(call(session, idle.keys, "events", {"limit": 3})) <= 3
    finally:
        session.close()


def test_error_types_map_to_http_statuses():
    assert http_status(CommandError("x")) == 400
    assert http_status(RunStateError("x")) == 409
    assert http_status(LimitError("gantry", "x beyond 500 mm")) == 422
    assert http_status(DeviceRejected("cam0", "no")) == 400
    assert http_status(DeviceTimeout("cam0", "late")) == 504
    assert http_status(DeviceDisconnected("cam0", "gone")) == 503
    assert http_status(DeviceError("cam0", "broke")) == 502
    assert http_status(SpoolFull("full")) == 507
    assert http_status(RuntimeError("bug")) == 500


def test_idle_preview_does_not_grab_an_externally_triggered_camera(idle, web):
    from agent.drivers.base import CameraSettings

    cam = idle.devices["cam0"]
    cam.configure(CameraSettings(trigger_mode="external"))
    web.hub.watch("cam0")
    try:
        time.sleep(0.3)
        grabs = web.hub.idle_grabs
        time.sleep(0.6)
        assert web.hub.idle_grabs == grabs
        cam.configure(CameraSettings(trigger_mode="software"))
        wait_until(lambda: web.hub.idle_grabs > grabs + 1)
    finally:
        web.hub.unwatch("cam0")
        cam.configure(CameraSettings(trigger_mode="software"))
