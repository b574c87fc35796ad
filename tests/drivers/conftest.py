"""Fixtures for driver tests: emulated boards with unique names, and bounded waits."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator

import pytest

from agent.drivers.fake_firmware import forget_boards


@pytest.fixture
def unique() -> Callable[[str], str]:
    """A fresh board name per test, so no emulator state leaks between tests."""
    return lambda prefix: f"{prefix}{uuid.uuid4().hex[:8]}"


@pytest.fixture(autouse=True)
def _drop_boards() -> Iterator[None]:
    yield
    forget_boards()


def eventually(predicate: Callable[[], object], timeout: float = 5.0, what: str = "condition") -> object:
    """Wait for a condition with a deadline (never a fixed sleep); fail with ``what`` if it never holds."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(0.002)


class Timer:
    """``with Timer() as t: ...`` then ``t.elapsed`` (s)."""

    def __enter__(self) -> Timer:
        self.start = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        self.elapsed = time.monotonic() - self.start
