"""The serial link layer: framing with an overall deadline, bounded input, timeouts, loss, traffic log."""

from __future__ import annotations

import threading
import time

import pytest

from agent.drivers.fake_firmware import board
from agent.drivers.serial_link import SerialLink
from agent.errors import DeviceDisconnected, DeviceTimeout, ProtocolError
from tests.drivers.conftest import Timer


@pytest.fixture
def loop():
    link = SerialLink("dev", "loop://", 115200, max_line=64)
    link.open()
    yield link
    link.close()


def test_lines_are_framed_and_cr_stripped(loop):
    loop.write(b"one\r\ntwo\npart")
    assert loop.read_line(0.5) == b"one" and loop.read_line(0.5) == b"two"
    assert loop.read_line(0.05) is None and loop.partial == b"part"
    loop.write(b"ial\n")
    assert loop.read_line(0.5) == b"partial"


def test_deadline_is_overall_even_while_bytes_trickle_in(loop):
    stop = threading.Event()

    def trickle() -> None:
        while not stop.is_set():
            loop.write(b"x")
            time.sleep(0.005)

    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    try:
        with (
            Timer() as timer,
            pytest.raises(DeviceTimeout, match=r"\[dev\] no reply within 0.30 s; partial line"),
        ):
            loop.expect_line(0.3, "reply")
    finally:
        stop.set()
        t.join()
    assert 0.3 <= timer.elapsed < 0.5  # pyserial's per-byte timeout would never have expired


def test_overlong_line_is_a_protocol_error_and_the_link_resyncs(loop):
    loop.write(b"y" * 100)
    with pytest.raises(ProtocolError, match="more than 64 bytes without a line end"):
        loop.read_line(0.5)
    loop.write(b"\nok\n")
    assert set(loop.read_line(0.5)) <= {ord("y")}  # the tail of the junk, then clean lines again
    assert loop.read_line(0.5) == b"ok"


def test_write_timeout_is_a_device_timeout():
    link = SerialLink("dev", "loop://", 300, write_timeout_s=0.05)
    link.open()
    with pytest.raises(DeviceTimeout, match=r"\[dev\] write to loop:// timed out"):
        link.write(b"z" * 1000)  # 1000 bytes at 300 baud take half a minute
    link.close()


def test_missing_port_is_disconnected():
    link = SerialLink("dev", "/dev/ttyDOESNOTEXIST0")
    with pytest.raises(DeviceDisconnected, match=r"\[dev\] cannot open serial port /dev/ttyDOESNOTEXIST0"):
        link.open()
    with pytest.raises(DeviceDisconnected, match="not open"):
        link.write(b"x")


def test_unplug_while_reading_is_disconnected(unique):
    url = f"grblsim://{unique('l')}?time_scale=0.01"
    link = SerialLink("dev", url)
    link.open()
    assert b"Grbl 1.1h" in (link.read_line(1.0) or b"") + (link.read_line(1.0) or b"")
    threading.Timer(0.05, board(url).unplug).start()
    with Timer() as t, pytest.raises(DeviceDisconnected, match="lost on read"):
        while True:  # whatever the board still sends, then the loss
            link.read_line(2.0)
    assert t.elapsed < 1.0 and not link.is_open
    board(url).replug()
    link.open()  # explicit reopen works once the device is back
    assert link.opens == 2
    link.close()


def test_traffic_is_recorded_and_logged(tmp_path):
    log = tmp_path / "traffic.log"
    link = SerialLink("dev", "loop://", traffic_log=log)
    link.open()
    link.write_line("hello")
    assert link.read_line(0.5) == b"hello"
    assert ">b'hello\\n'" in link.recent_traffic() and "<b'hello\\n'" in link.recent_traffic()
    link.close()
    text = log.read_text()
    assert "tx b'hello\\n'" in text and "rx b'hello\\n'" in text


def test_read_bytes_waits_for_exactly_n(loop):
    loop.write(b"\xa1")
    threading.Timer(0.05, lambda: loop.write(b"\xf1\x00")).start()
    assert loop.read_bytes(2, 1.0) == b"\xa1\xf1"
    assert loop.read_bytes(4, 0.05) == b"\x00"
