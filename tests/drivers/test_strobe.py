"""Strobe / trigger controller on the MCU protocol: pulses, timestamps, the duty-cycle guard, faults."""

from __future__ import annotations

import pytest

from agent.drivers.base import Trigger
from agent.drivers.fake_firmware import board
from agent.drivers.mcu_protocol import McuError
from agent.drivers.mcu_strobe import McuStrobe, McuStrobeOptions
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    LimitError,
    ProtocolError,
)
from tests.drivers.conftest import Timer, eventually


def make(url: str, **over: object) -> McuStrobe:
    opts = dict(port=url, channels=[1, 2], trigger_outputs=[1], reply_timeout_s=0.3, hello_timeout_s=1.0)
    opts.update(over)
    return McuStrobe("strobe", McuStrobeOptions(**opts))


@pytest.fixture
def surl(unique) -> str:
    return f"mcusim://{unique('s')}?board=strobe"  # real time: the duty window is 1 s on both sides


@pytest.fixture
def strobe(surl):
    s = make(surl)
    s.open()
    yield s
    s.close()


def trig(i: int = 0) -> Trigger:
    return Trigger(trigger_id=f"t{i}", requested_ns=0)


def assert_dark(emu) -> None:
    eventually(lambda: not emu.lit and emu.armed is None, 2.0, "the strobes to be off")


def test_fire_returns_controller_timestamps(strobe, surl):
    emu = board(surl)
    out = strobe.fire(trig(), pulse_us=500.0, delay_us=200.0)
    assert out["trigger_id"] == "t0" and out["pulse_us"] == 500.0
    assert [s["output"] for s in out["strobes"]] == [1, 2] and [t["output"] for t in out["triggers"]] == [1]
    start = out["strobes"][0]["start_us"]
    assert start - out["triggers"][0]["start_us"] == 200  # strobes fire the delay after the trigger edge
    assert out["controller_t_us"] == out["triggers"][0]["start_us"]
    assert [p[0] for p in emu.pulses] == [1, 2]
    assert_dark(emu)  # the pulse ends by itself


def test_duty_cycle_guard_refuses_before_sending(strobe, surl):
    emu = board(surl)
    for i in range(10):
        strobe.fire(trig(i), pulse_us=10_000.0)  # 10 x 10 ms within a second = 10 %: still allowed
    n = len(emu.requests)
    with pytest.raises(LimitError, match=r"\[strobe\].*duty cycle.*10%"):
        strobe.fire(trig(10), pulse_us=100.0)
    with pytest.raises(LimitError, match="outside"):
        strobe.fire(trig(11), pulse_us=20_000.0)
    assert len(emu.requests) == n  # nothing reached the controller


def test_controller_duty_guard_is_a_limit_error(surl):
    s = make(surl, max_duty=1.0)  # our guard off: the controller's own 10 % guard still holds
    s.open()
    try:
        for i in range(10):
            s.fire(trig(i), pulse_us=10_000.0)
        with pytest.raises(LimitError, match="controller refused"):
            s.fire(trig(11), pulse_us=10_000.0)
        assert_dark(board(surl))
    finally:
        s.close()


def test_missing_output_is_refused(surl):
    s = make(surl, channels=[1, 5])
    with pytest.raises(DeviceRejected, match="no output"):
        s.open()


def test_error_reply_turns_strobes_off(strobe, surl):
    emu = board(surl)
    emu.faults.error_next = 10
    with pytest.raises(McuError) as info:
        strobe.fire(trig(), pulse_us=500.0)
    assert info.value.code == 10 and info.value.device == "strobe"
    assert_dark(emu)


@pytest.mark.parametrize(
    "knob,value", [("silent", True), ("garble_lines", 1), ("drop_bytes", 3), ("partial_lines", 1)]
)
def test_wire_faults_are_typed_and_leave_strobes_off(strobe, surl, knob, value):
    emu = board(surl)
    setattr(emu.faults, knob, value)
    with Timer() as t, pytest.raises((DeviceTimeout, ProtocolError)) as info:
        strobe.fire(trig(), pulse_us=500.0)
    assert t.elapsed < 2.0 and info.value.device == "strobe"
    emu.faults.silent = False
    strobe.safe()
    assert_dark(emu)


def test_disconnect_then_replug(surl):
    s = make(surl, reconnect="idle")
    s.open()
    emu = board(surl)
    emu.unplug()
    with Timer() as t, pytest.raises(DeviceDisconnected):
        eventually(lambda: not s.link.is_open, 2.0, "the loss to be seen")
        s.fire(trig(), pulse_us=500.0)
    assert t.elapsed < 2.0
    s.safe()  # never raises
    assert not emu.lit  # a board without power is dark
    emu.replug()
    out = s.fire(trig(1), pulse_us=500.0)  # camera-less outputs may reconnect between steps
    assert out["strobes"] and s.health()["reconnects"] == 1
    s.close()


def test_late_hello(unique):
    url = f"mcusim://{unique('s')}?board=strobe&time_scale=0.01&late_banner_s=0.3"
    s = make(url, hello_timeout_s=2.0)
    s.open()
    assert s.probe()["firmware"] == "1.3.0"
    s.close()


def test_close_turns_strobes_off(surl):
    s = make(surl)
    s.open()
    emu = board(surl)
    s.request("ARM", ch=[1], pulse_us=5000.0)
    s.close()
    assert emu.armed is None and not emu.lit
    assert "OFF" in emu.requests[-2:]


def test_fire_when_closed_names_the_device(surl):
    s = make(surl)
    with pytest.raises(DeviceError, match=r"^\[strobe\]"):
        s.fire(trig(), pulse_us=100.0)
