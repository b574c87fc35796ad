"""The phone page end to end in headless Chromium at a phone viewport (390x844), on the simulated rig."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from .conftest import wait_until

playwright = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture()
def phone(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM}")
    with playwright.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"),
            executable_path=CHROMIUM,
            headless=True,
            args=ARGS,
            viewport={"width": 390, "height": 844},
            device_scale_factor=2,
            is_mobile=True,
            has_touch=True,
            bypass_csp=True,
        )  # the page's CSP forbids eval, which wait_for_function needs
        context.set_default_timeout(20_000)
        try:
            yield context.pages[0] if context.pages else context.new_page()
        finally:
            context.close()


def wait_for_run(page, previous_run_id: str | None, state: str) -> None:
    """Wait until the page shows a run other than ``previous_run_id`` in ``state``."""
    page.wait_for_function(
        "([old, state]) => { const d = document.getElementById('run-line').dataset;"
        " return d.runId && d.runId !== old && d.state === state; }",
        arg=[previous_run_id, state],
    )


def brightness(png: bytes) -> float:
    return float(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE).mean())


def test_phone_page_end_to_end(web, idle, phone):
    page = phone
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))

    # pairing: the link's token becomes a cookie and leaves the address bar
    page.goto(web.pairing_url, wait_until="domcontentloaded")
    page.wait_for_url(web.url + "/", wait_until="domcontentloaded")
    page.wait_for_selector("body[data-ready='1']")
    assert "token" not in page.url
    assert page.locator("#rig").inner_text() == "webtest"
    assert page.locator("#state").inner_text() == "idle"

    # the live preview plays and changes
    preview = page.locator("#preview")
    page.wait_for_function("document.getElementById('preview').naturalWidth > 0")
    first = preview.screenshot()
    time.sleep(0.8)
    second = preview.screenshot()
    assert first != second
    bright_before = brightness(second)

    # a new exposure shows in the next frame's metadata (and in the picture)
    page.fill("#exposure", "2500")
    page.click("#apply")
    page.wait_for_selector("#frame-meta[data-exposure='2500']")
    assert "2500 µs" in page.locator("#frame-meta").inner_text()
    time.sleep(0.6)  # let the MJPEG <img> show a frame taken with the new exposure
    assert brightness(preview.screenshot()) < 0.7 * bright_before
    page.fill("#exposure", "10000")
    page.click("#apply")
    page.wait_for_selector("#frame-meta[data-exposure='10000']")

    # a test capture from the trigger button lands among the last frames
    page.click("#trigger")
    page.wait_for_selector("#toast.show:text('captured')")
    page.wait_for_selector("#thumbs img")

    # a sweep on the simulated rig, watched to 100 %
    page.select_option("#plan", "sweep")
    page.fill("#param-views", "12")
    previous = page.locator("#run-line").get_attribute("data-run-id")  # an earlier test's run, if any
    page.click("#start")
    wait_for_run(page, previous, "completed")
    assert page.locator("#run-progress").inner_text() == "100 %"
    assert page.locator("#run-bar").get_attribute("aria-valuenow") == "100"
    assert "12/12 frames" in page.locator("#run-line").inner_text()
    page.wait_for_selector("#log li[data-to='completed']")
    page.wait_for_selector("#thumbs img")
    run_id = page.locator("#run-line").get_attribute("data-run-id")
    assert idle.runs[run_id]["state"] == "completed"
    ARTIFACTS.mkdir(exist_ok=True)
    page.wait_for_function(
        "[...document.querySelectorAll('#thumbs img')].every(i => i.complete && i.naturalWidth)"
    )
    page.evaluate("window.scrollTo(0, 0); document.getElementById('toast').style.display = 'none'")
    page.screenshot(path=str(ARTIFACTS / "phone.png"), full_page=True)  # the artifact: a finished sweep
    page.screenshot(path=str(ARTIFACTS / "phone-viewport.png"))
    page.evaluate("document.getElementById('toast').style.display = ''")
    assert (ARTIFACTS / "phone.png").stat().st_size > 10_000

    # another run, aborted from the page
    page.select_option("#plan", "slow")
    page.click("#start")
    wait_for_run(page, run_id, "running")
    wait_until(lambda: idle.engine.run.next_step >= 2, timeout=15)
    page.click("#pause")
    page.wait_for_selector("#run-line[data-state='paused']")
    page.wait_for_selector("#state:text('paused')")
    page.click("#resume")
    page.wait_for_selector("#run-line[data-state='running']")
    page.click("#abort")
    page.wait_for_selector("#run-line[data-state='aborted']")
    page.wait_for_selector("#log li[data-to='aborted']")
    assert idle.engine.run.state.value == "aborted"
    assert idle.engine.run.next_step < len(idle.engine.run.steps)

    # motion from the page: rotate the turntable and see its position
    page.wait_for_selector("#state:text('idle')")
    page.fill("#angle-turntable", "45")
    page.locator("[data-device='turntable'] button", has_text="Rotate").click()
    page.wait_for_selector("#pos-turntable:text('45.0°')")
    page.locator("[data-device='gantry'] button", has_text="X +").click()
    page.wait_for_selector("#pos-gantry:text('x 10.0 y 0.0 z 0.0 mm')")
    page.locator("[data-device='gantry'] button", has_text="Home gantry").click()
    page.wait_for_selector("#pos-gantry:text('x 0.0 y 0.0 z 0.0 mm')")

    page.screenshot(path=str(ARTIFACTS / "phone-aborted.png"))

    # the API reference renders from the schema, offline
    page.click("text=API reference")
    page.wait_for_selector("h2:text('PUT /api/cameras/{camera}/settings')")
    assert "exposure_us: number (minimum 1, maximum 1000000)" in page.inner_text("main")
    assert not errors, errors
