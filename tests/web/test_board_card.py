"""The phone page shows the board's field state (heat, card, clock) and logs USB and clock events."""

from __future__ import annotations

import pytest

from agent.board import _event

from .test_browser import ARTIFACTS, phone  # noqa: F401  (the Chromium fixture)

pytest.importorskip("playwright.sync_api")


def test_board_card_and_events(web, idle, phone):  # noqa: F811
    page = phone
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    idle.board.clock_source = lambda: False  # the kernel says: not synchronised (a Pi after a power cut)
    page.goto(web.pairing_url, wait_until="domcontentloaded")
    page.wait_for_url(web.url + "/", wait_until="domcontentloaded")
    page.wait_for_selector("body[data-ready='1']")
    page.wait_for_selector("#board li[data-board='Card']")
    assert "GB free" in page.locator("#board li[data-board='Card']").inner_text()
    page.wait_for_function(
        "() => document.getElementById('board-warnings').textContent.includes('clock not synchronised')"
    )
    assert "NOT synchronised" in page.locator("#board li[data-board='Clock']").inner_text()

    idle.publish_event(_event("usb_added", bus_path="1-1.3", device="2341:0043 85736323838351F0E1E1"))
    idle.board.clock_source = lambda: True
    page.wait_for_selector("#log li[data-board-event='usb_added']")
    assert "usb added 1-1.3 2341:0043" in page.locator("#log li[data-board-event='usb_added']").inner_text()
    page.wait_for_selector("#log li[data-board-event='clock']")  # the status loop saw the clock come right
    page.wait_for_function(
        "() => !document.getElementById('board-warnings').textContent.includes('clock not synchronised')"
    )
    ARTIFACTS.mkdir(exist_ok=True)
    page.locator("#board-card").screenshot(path=str(ARTIFACTS / "phone-board.png"))
    assert not errors, errors
