"""End to end: a hard-limit alarm mid-raster on the GRBL emulator behind a pty faults the run with the
cause named; the phone page (headless Chromium) shows the alarm and its meaning, re-homes the gantry
from its button, the event log names who cleared it, and the raster then runs to completion, all
without restarting the agent."""

from __future__ import annotations

import pytest

from .conftest import wait_until
from .device_rig import grbl_rig
from .test_browser import phone  # noqa: F401 (headless Chromium at a phone viewport)

playwright = pytest.importorskip("playwright.sync_api")


def run_events(agent, run_id: str, kind: str) -> list[dict]:
    return [e for e in agent.events if e.get("run_id") == run_id and e.get("type") == kind]


def test_hard_limit_mid_raster_recovered_from_the_phone_page_then_the_raster_completes(tmp_path, phone):  # noqa: F811 (phone: the fixture)
    with grbl_rig(tmp_path) as (agent, emu, _):
        page = phone
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(agent.web.pairing_url, wait_until="domcontentloaded")
        page.wait_for_url(agent.web.url + "/", wait_until="domcontentloaded")
        page.wait_for_selector("body[data-ready='1']")
        assert page.locator("#alarm-card").is_hidden()

        # the raster starts; after its first target the next move trips a limit switch
        run = agent.engine.start("raster", agent.config.plans["raster"])
        wait_until(lambda: run_events(agent, run.run_id, "step"), timeout=30)
        emu.faults.alarm_mid_move = 1
        wait_until(lambda: run.state.value == "faulted", timeout=30)
        assert "ALARM:1" in run.error and "Hard limit" in run.error and "gantry" in run.error
        assert 1 in emu.alarms

        # the page shows the alarm, what it means, and the ways out
        page.wait_for_selector("#alarm-card .alarm-dev[data-device='gantry'][data-alarm='1']")
        card = page.locator("#alarm-card")
        assert "ALARM 1" in card.inner_text() and "Hard limit triggered" in card.inner_text()
        assert page.locator("#clear-gantry-home").inner_text() == "Home"
        assert page.locator("#clear-gantry-recover").is_visible()
        assert page.locator("#clear-gantry-unlock").count() == 0  # allow_unlock is off in this rig

        page.click("#clear-gantry-home")  # reset (on GRBL's timing) + $H
        page.wait_for_selector("#alarm-card", state="hidden", timeout=30_000)
        entry = page.locator("#log li[data-command='home'][data-device='gantry']")
        entry.wait_for()
        assert entry.get_attribute("data-cleared") == "1"
        assert "by http 127.0.0.1 cookie token" in entry.inner_text()
        assert "cleared ALARM 1" in entry.inner_text()
        gantry = agent.devices["gantry"]
        assert gantry.homed and gantry.health()["ok"] and emu.state == "Idle"
        event = next(e for e in agent.events if e.get("type") == "device_command")
        assert event["by"].startswith("http 127.0.0.1 cookie token ") and event["cleared_alarm"]

        # the same raster again, started from the page, to completion: no agent restart
        page.select_option("#plan", "raster")
        page.click("#start")
        wait_until(lambda: agent.engine.run is not run and not agent.engine.busy(), timeout=60)
        again = agent.engine.run
        assert again.state.value == "completed", again.error
        assert again.progress()["frames_sent"] == 6
        page.wait_for_selector("#log li[data-to='completed']")
        assert not errors
