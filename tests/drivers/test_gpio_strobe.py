"""GPIO strobe through libgpiod 2, with a fake line request that records every edge."""

from __future__ import annotations

import sys
import time

import pytest
from gpiod.line import Direction, Value

from agent.drivers.base import Trigger
from agent.drivers.gpio_strobe import GpioStrobe, GpioStrobeOptions
from agent.errors import DeviceError, LimitError


class FakeLineRequest:
    """Stands in for ``gpiod.LineRequest``: records (time_ns, offset, value) for each change."""

    def __init__(self, path: str, consumer: str, config: dict):
        self.path, self.consumer = path, consumer
        ((offsets, settings),) = config.items()
        assert settings.direction == Direction.OUTPUT and settings.output_value == Value.INACTIVE
        self.values = {off: Value.INACTIVE for off in offsets}
        self.edges: list[tuple[int, int, Value]] = []
        self.released = False
        self.fail_next = False

    def set_values(self, values: dict) -> None:
        if self.fail_next:
            self.fail_next = False
            raise OSError("line request revoked")
        now = time.monotonic_ns()
        for off, v in values.items():
            assert off in self.values, f"line {off} was not requested"
            if self.values[off] != v:
                self.edges.append((now, off, v))
            self.values[off] = v

    def release(self) -> None:
        self.released = True


@pytest.fixture
def strobe():
    requests: list[FakeLineRequest] = []

    def request_lines(path, consumer=None, config=None):
        req = FakeLineRequest(path, consumer, config)
        requests.append(req)
        return req

    s = GpioStrobe(
        "led",
        GpioStrobeOptions(
            chip="/dev/gpiochip4", strobe_lines=[17, 27], trigger_lines=[22], trigger_pulse_us=100.0
        ),
        request_lines=request_lines,
    )
    s.open()
    s.fake = requests[0]
    yield s
    s.close()


def trig(i: int = 0) -> Trigger:
    return Trigger(trigger_id=f"t{i}", requested_ns=0)


def test_lines_requested_inactive_and_released(strobe):
    fake = strobe.fake
    assert fake.path == "/dev/gpiochip4" and set(fake.values) == {17, 27, 22}
    assert all(v == Value.INACTIVE for v in fake.values.values())
    strobe.close()
    assert fake.released


def test_pulse_width_delay_and_trigger(strobe):
    fake = strobe.fake
    t_call = time.monotonic_ns()
    out = strobe.fire(trig(), pulse_us=2000.0, delay_us=500.0)
    rises = {off: t for t, off, v in fake.edges if v == Value.ACTIVE}
    falls = {off: t for t, off, v in fake.edges if v == Value.INACTIVE}
    assert set(rises) == {17, 27, 22} and set(falls) == {17, 27, 22}
    assert rises[17] == rises[27] == rises[22]  # strobes and trigger go together
    assert (rises[17] - t_call) / 1e3 >= 500.0  # the delay was honoured
    width_us = (falls[17] - rises[17]) / 1e3
    # never short; late only by scheduling: another Python thread may hold the GIL for a switch interval
    slack_us = 600.0 + 2 * sys.getswitchinterval() * 1e6
    assert 2000.0 <= width_us < 2000.0 + slack_us
    assert 100.0 <= (falls[22] - rises[22]) / 1e3 < 100.0 + slack_us
    assert out["pulse_us"] == pytest.approx(width_us, abs=slack_us)  # the driver's own timestamps agree
    assert all(v == Value.INACTIVE for v in fake.values.values())


def test_duty_guard(strobe):
    for i in range(10):
        strobe.fire(trig(i), pulse_us=10_000.0)
    edges = len(strobe.fake.edges)
    with pytest.raises(LimitError, match=r"\[led\].*duty cycle"):
        strobe.fire(trig(99), pulse_us=1000.0)
    assert len(strobe.fake.edges) == edges  # nothing toggled


def test_failure_mid_pulse_drives_everything_inactive(strobe):
    fake = strobe.fake
    strobe.fire(trig(), pulse_us=100.0)
    fake.values[17] = Value.ACTIVE  # as if a pulse were in progress
    fake.fail_next = True
    with pytest.raises(OSError):
        strobe.fire(trig(1), pulse_us=500.0)
    assert all(v == Value.INACTIVE for v in fake.values.values())
    assert not strobe.lit


def test_missing_chip_is_a_device_error():
    def refuse(path, consumer=None, config=None):
        raise OSError(2, "No such file or directory")

    s = GpioStrobe("led", GpioStrobeOptions(chip="/dev/gpiochip9", strobe_lines=[4]), request_lines=refuse)
    with pytest.raises(DeviceError, match=r"\[led\] cannot request lines \[4\] on /dev/gpiochip9"):
        s.open()
    with pytest.raises(DeviceError, match="not open"):
        s.fire(trig(), pulse_us=100.0)
