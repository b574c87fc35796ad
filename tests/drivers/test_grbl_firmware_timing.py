"""The GRBL emulator's firmware timing and quirks (each modelled on gnea/grbl 1.1h), spoken to raw over
a pyserial port, and the driver's handling of them: reset window, late ok, silence, Check Limits, ..."""

from __future__ import annotations

import os
import threading
import time

import pytest
import serial

from agent.drivers.fake_firmware import board
from agent.drivers.fake_firmware.grbl import GrblBoard
from agent.drivers.fake_firmware.pty import PtyBridge
from agent.drivers.grbl import GrblAlarm
from agent.errors import DeviceTimeout, LimitError, MotionFault
from tests.drivers.conftest import Timer, eventually
from tests.drivers.test_grbl import make


class Raw:
    """A bare serial client of the emulator: lines in, lines out, with timestamps."""

    def __init__(self, url: str):
        self.port = serial.serial_for_url(url, timeout=0.02)
        self.lines: list[tuple[float, str]] = []
        self._buf = b""

    def send(self, data: bytes | str) -> None:
        self.port.write(data.encode() if isinstance(data, str) else data)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._buf += self.port.read(256)
            while b"\n" in self._buf:
                line, self._buf = self._buf.split(b"\n", 1)
                if line.strip():
                    self.lines.append((time.monotonic(), line.decode().strip()))

    def wait_for(self, text: str, timeout: float = 3.0) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, line in self.lines:
                if line.startswith(text):
                    return t
            self.pump(0.01)
        raise AssertionError(f"no {text!r} within {timeout} s; got {[x for _, x in self.lines]}")

    def texts(self) -> list[str]:
        return [x for _, x in self.lines]

    def clear(self) -> None:
        self.pump(0.05)
        self.lines.clear()


@pytest.fixture
def raw(unique):
    url = f"grblsim://{unique('raw')}?time_scale=0.01"
    r = Raw(url)
    r.wait_for("Grbl 1.1h")
    r.send("$H\n")
    r.wait_for("ok")
    r.clear()
    yield r, board(url)
    r.port.close()


def hit_the_switch(r: Raw) -> float:
    """Drive X onto its homing switch (MPos 0): a hard limit. Returns when ALARM:1 arrived."""
    r.send("G53 G1 X0 F6000\nG4 P0\n")
    return r.wait_for("ALARM:1")


def test_hard_limit_reset_inside_the_report_window_is_lost(raw):
    r, emu = raw
    t_alarm = hit_the_switch(r)
    r.send(b"\x18")  # 0.0x s after the alarm: inside report_alarm_message()'s 500 ms
    t_msg = r.wait_for("[MSG:Reset to continue]")
    assert 0.45 < t_msg - t_alarm < 1.5
    r.pump(0.3)
    assert not any(x.startswith("Grbl") for x in r.texts()), "the early reset must be discarded"
    assert emu.lost_resets == 1
    r.send(b"\x18")
    r.wait_for("Grbl 1.1h")


def test_ok_for_the_aborted_line_comes_after_the_reset_before_the_banner(raw):
    r, emu = raw
    hit_the_switch(r)
    r.wait_for("[MSG:Reset to continue]")
    assert "ok" not in r.texts()[r.texts().index("ALARM:1") :]  # the G4 P0 is still owed
    r.send(b"\x18")
    r.wait_for("Grbl 1.1h")
    after = r.texts()[r.texts().index("[MSG:Reset to continue]") + 1 :]
    assert after[0] == "ok" and after[1].startswith("Grbl 1.1h")


def test_check_limits_after_a_reset_with_a_switch_pressed_and_pn_only_while_active(raw):
    r, emu = raw
    r.send("?")
    r.wait_for("<Idle")
    assert "Pn:" not in r.lines[-1][1]  # no pin active: no Pn field at all
    hit_the_switch(r)
    r.wait_for("[MSG:Reset to continue]")
    r.send(b"\x18")
    r.wait_for("[MSG:'$H'|'$X' to unlock]")
    banner = next(i for i, x in enumerate(r.texts()) if x.startswith("Grbl"))
    assert r.texts()[banner + 1 : banner + 3] == ["[MSG:Check Limits]", "[MSG:'$H'|'$X' to unlock]"]
    r.clear()
    r.send("?")
    r.wait_for("<Alarm")
    assert "|Pn:X" in r.lines[-1][1]


def test_no_status_while_locked_and_the_reset_drops_the_queued_request(raw):
    r, emu = raw
    hit_the_switch(r)
    r.wait_for("[MSG:Reset to continue]")
    r.clear()
    r.send("?")
    r.pump(0.3)
    assert not any(x.startswith("<") for x in r.texts())
    r.send(b"\x18")
    r.wait_for("[MSG:'$H'|'$X' to unlock]")
    r.pump(0.1)
    assert not any(x.startswith("<") for x in r.texts()), "main.c clears sys_rt_exec_state on reset"


def test_no_status_while_homing_the_queued_request_answered_after(raw):
    r, emu = raw
    r.send("G53 G1 X-300 Z-100 F6000\nG4 P0\n")
    r.wait_for("ok")
    eventually(lambda: r.texts().count("ok") >= 2 or r.pump(0.01), 5.0, "the move")
    r.clear()
    r.send("$H\n")
    eventually(lambda: emu.state == "Home", 2.0, "homing")
    r.send("?")
    r.pump(0.05)
    assert not any(x.startswith("<") for x in r.texts())
    r.wait_for("<Idle", timeout=5.0)
    assert r.texts()[0] == "ok" and r.texts()[1].startswith("<Idle")  # ok of $H, then the report


def test_homing_failure_reboots_by_itself_after_the_report_delay(raw):
    r, emu = raw
    emu.faults.alarm_mid_move = 9  # the switch not found halfway through $H
    r.send("$H\n")
    t_alarm = r.wait_for("ALARM:9")
    t_banner = r.wait_for("Grbl 1.1h")  # limits_go_home() called mc_reset(): no reset needed
    assert 0.45 < t_banner - t_alarm < 1.5
    texts = r.texts()
    assert texts[texts.index("ALARM:9") + 1] == "ok"  # the $H line's own status, before the banner
    r.wait_for("[MSG:'$H'|'$X' to unlock]")
    assert emu.state == "Alarm" and "[MSG:Reset to continue]" not in texts


def test_reset_while_moving_is_alarm_3_then_the_owed_ok_then_the_banner(raw):
    r, emu = raw
    r.send("G53 G1 X-500 F3000\nG4 P0\n")
    eventually(lambda: emu.segment is not None, 2.0, "the move")
    r.send(b"\x18")
    t_alarm = r.wait_for("ALARM:3")
    t_banner = r.wait_for("Grbl 1.1h")
    assert 0.45 < t_banner - t_alarm < 1.5
    texts = r.texts()
    assert texts[texts.index("ALARM:3") + 1] == "ok" and texts[texts.index("ALARM:3") + 2].startswith("Grbl")


def test_wco_in_the_first_report_after_reset_then_ov_then_every_tenth(raw):
    r, emu = raw
    r.send(b"\x18")
    r.wait_for("Grbl")
    r.clear()
    for _ in range(12):
        r.send("?")
        r.pump(0.02)
    r.pump(0.1)
    reports = [x for x in r.texts() if x.startswith("<")]
    assert len(reports) == 12
    assert "|WCO:" in reports[0] and "|Ov:" not in reports[0]
    assert "|Ov:" in reports[1] and "|WCO:" not in reports[1]
    assert [i for i, x in enumerate(reports) if "|WCO:" in x] == [0, 10]


def test_line_limit_counts_stored_characters_only(raw):
    r, emu = raw
    body = "G4P0" + "(" + "x" * 40 + ")"  # comments are not stored
    r.send(body + " " * 60 + "\n")  # nor spaces: 4 stored characters in a 105-byte line
    r.wait_for("ok")
    r.clear()
    r.send("G4P0" + "0" * 76 + "\n")  # 80 stored characters: one too many
    r.wait_for("error:11")


def test_homing_time_follows_max_rates_z_first_then_xy(unique):
    url = f"grblsim://{unique('h')}?time_scale=0.01&s112=300&power_up_mpos=-600,-400,-150"
    r = Raw(url)
    r.wait_for("Grbl")
    emu = board(url)
    r.send("$H\n")
    r.wait_for("ok", 10.0)
    s = emu.settings
    z = 150 / (300 / 60) + 2 * s[27] / (300 / 60)
    xy = max(600, 400) / (s[25] / 60) + 2 * s[27] / (s[25] / 60)
    assert emu.homing_s == pytest.approx(z + xy + 2 * s[27] / (s[24] / 60), rel=1e-6)
    r.port.close()


def test_pty_open_is_not_a_reset(unique):
    with PtyBridge("grblsim", unique("pty"), GrblBoard, time_scale=0.01) as bridge:
        eventually(lambda: bridge.board.booted, 2.0, "the board to boot")
        resets = bridge.board.alarms.copy(), bridge.board.reports
        fd = os.open(bridge.path, os.O_RDWR | os.O_NOCTTY)
        os.close(fd)
        time.sleep(0.05)
        assert bridge.board.booted and (bridge.board.alarms, bridge.board.reports) == resets


# -- the driver on this timing ------------------------------------------------------------------
@pytest.fixture
def url(unique) -> str:
    return f"grblsim://{unique('g')}?time_scale=0.01"


def test_default_soft_limits_keep_the_pull_off_from_the_switch(url):
    g = make(url)
    g.open()
    g.home()
    lo, hi = g._limits()[0]
    assert (lo, hi) == (0.0, 600.0 - board(url).settings[27])
    with pytest.raises(LimitError, match="soft limits"):
        g.move_to(600.0, 10.0, 10.0)
    assert g.move_to(hi, 10.0, 10.0)[0] == pytest.approx(hi, abs=0.01)
    assert not board(url).alarms
    g.close()


def test_recover_after_a_real_hard_limit_works_the_first_time(url):
    g = make(url, soft_limits_mm=((0, 600), (0, 400), (0, 150)))  # a config without the margin
    g.open()
    g.home()
    emu = board(url)
    with pytest.raises(GrblAlarm) as info:
        g.move_to(600.0, 100.0, 100.0)
    assert info.value.code == 1
    g.safe()  # the engine's safe(): sends nothing into the alarm's 500 ms window
    g.soft_reset()  # a reset right after the alarm (as the old driver's stop did): GRBL discards it
    eventually(lambda: emu.lost_resets == 1, 2.0, "the early reset to be discarded")
    with Timer() as t:
        g.recover()
    assert g.homed and emu.state == "Idle" and g.health()["ok"]
    assert t.elapsed < 5.0
    assert g.faults == 1, "the late ok of the aborted G4 P0 must not be another fault"
    assert g.orphans >= 1
    assert g.move_to(300.0, 200.0, 100.0) == pytest.approx((300.0, 200.0, 100.0), abs=0.01)
    g.close()


def test_stop_mid_move_is_not_taken_for_planner_drained(url):
    g = make(url)
    g.open()
    g.home()
    out: dict[str, BaseException] = {}

    def move() -> None:
        try:
            g.move_to(10.0, 10.0, 10.0)
        except BaseException as exc:
            out["error"] = exc

    th = threading.Thread(target=move)
    th.start()
    eventually(lambda: board(url).segment is not None, 3.0, "the move to start")
    g.stop()
    th.join(5.0)
    assert isinstance(out.get("error"), MotionFault)
    assert "from the target" not in str(out["error"]) and "reset" in str(out["error"])
    eventually(lambda: g.orphans >= 1, 2.0, "the aborted G4 P0's ok")
    assert g._fault is None, "the late ok is expected, not a protocol fault"
    assert g.move_to(300.0, 200.0, 100.0) == pytest.approx((300.0, 200.0, 100.0), abs=0.01)
    g.close()


def test_home_timeout_from_max_rates_and_a_timeout_resets_the_board(unique):
    url = f"grblsim://{unique('g')}?time_scale=0.01&s112=300"
    g = make(url)
    g.open()
    g.move_to  # noqa: B018 -- homing from power-up (mid-travel)
    g.home()  # $112 = 300 mm/min: the Z seek alone is 45 s unscaled; the timeout must cover it
    emu = board(url)
    assert g._home_timeout() > emu.homing_s * 0.01
    g.options = g.options.model_copy(update={"home_timeout_s": 0.05})
    emu.offset = [-600.0, -400.0, -150.0]  # far from the switches again
    emu.homed = False
    with pytest.raises(DeviceTimeout):
        g.home()
    eventually(lambda: emu.state != "Home", 3.0, "the reset to stop homing")
    assert 6 in emu.alarms  # Homing fail: the active homing cycle was reset
    g.close()


def test_driver_counts_stored_characters_for_the_line_limit(url):
    g = make(url)
    g.open()
    assert g.command("$G" + " " * 90)[0].startswith("[GC:")  # long in bytes, 2 stored characters
    with pytest.raises(LimitError, match="line buffer"):
        g.send_line("G4P0" + "0" * 76)
    g.close()


def test_soft_limit_alarm_with_unlock_allowed_recovers_by_unlock_keeping_the_position(url):
    g = make(url, allow_unlock=True, soft_limits_mm=((0, 700), (0, 400), (0, 150)))
    g.open()
    g.home()
    emu = board(url)
    g.move_to(300.0, 200.0, 100.0)
    with pytest.raises(GrblAlarm) as info:
        g.move_to(650.0, 200.0, 100.0)  # beyond GRBL's own $130: ALARM:2 before any motion
    assert info.value.code == 2
    assert g.health()["clear_with"] == ["unlock", "home", "recover"]
    homings = emu.commands.count("$H")
    g.unlock()  # reset after "Reset to continue", resynchronise, $X: no homing needed
    assert emu.commands.count("$H") == homings and "$X" in emu.commands
    assert g.homed and g.alarm is None and g.recoveries[-1]["action"] == "unlock"
    assert g.position() == pytest.approx((300.0, 200.0, 100.0), abs=0.01)
    assert g.move_to(310.0, 210.0, 100.0) == pytest.approx((310.0, 210.0, 100.0), abs=0.01)
    g.close()
