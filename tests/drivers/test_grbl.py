"""GRBL 1.1 driver against the GRBL emulator: normal operation and every fault knob."""

from __future__ import annotations

import os
import threading

import pytest

from agent.drivers.fake_firmware import board
from agent.drivers.fake_firmware.grbl import GrblBoard
from agent.drivers.fake_firmware.pty import PtyBridge
from agent.drivers.grbl import (
    GrblAlarm,
    GrblError,
    GrblGantry,
    GrblGantryOptions,
    GrblSoftLimitAlarm,
    parse_status,
)
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    LimitError,
    MotionFault,
    ProtocolError,
)
from tests.drivers.conftest import Timer, eventually

TRAVEL = (600.0, 400.0, 150.0)  # the emulator's $130-$132


def make(url: str, **over: object) -> GrblGantry:
    opts = dict(
        port=url,
        max_travel_mm=TRAVEL,
        steps_per_mm=(80.0, 80.0, 400.0),
        time_scale=0.01,
        status_poll_s=0.01,
        status_timeout_s=0.3,
        reply_timeout_s=0.5,
        banner_timeout_s=0.5,
        timeout_margin_s=1.0,
        feed_mm_min=6000.0,
    )
    opts.update(over)
    return GrblGantry("gantry", GrblGantryOptions(**opts))


@pytest.fixture
def url(unique) -> str:
    return f"grblsim://{unique('g')}?time_scale=0.01"


@pytest.fixture
def gantry(url):
    g = make(url)
    g.open()
    yield g
    g.safe()
    g.close()


def assert_stopped(emu: GrblBoard) -> None:
    """Safe state: nothing moving and nothing left in the planner."""
    eventually(
        lambda: (
            emu.segment is None
            and emu.hold_segment is None
            and not emu.planner
            and emu.state in ("Idle", "Alarm", "Hold:0")
        ),
        3.0,
        "motion to stop",
    )


def moving(emu: GrblBoard) -> bool:
    return emu.segment is not None


def start_move(g: GrblGantry, *target: float) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            out["pos"] = g.move_to(*target)
        except Exception as exc:
            out["exc"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def finish(t: threading.Thread, out: dict, timeout: float = 5.0) -> dict:
    t.join(timeout)
    assert not t.is_alive(), "move_to did not return"
    return out


# -- parsing --------------------------------------------------------------------------------
def test_status_report_fields_are_parsed():
    s = parse_status(
        "<Hold:0|MPos:-1.000,-2.500,3.000|Bf:15,127|Ln:42|FS:500,8000|Pn:XZP|"
        "WCO:1.000,1.000,0.000|Ov:100,50,120|A:SFM>"
    )
    assert (s.state, s.substate, s.mpos, s.planner_free, s.rx_free, s.line) == (
        "Hold",
        0,
        (-1.0, -2.5, 3.0),
        15,
        127,
        42,
    )
    assert (s.feed, s.spindle, s.pins, s.wco, s.overrides, s.accessories) == (
        500.0,
        8000.0,
        "XZP",
        (1.0, 1.0, 0.0),
        (100, 50, 120),
        "SFM",
    )
    w = parse_status("<Run|WPos:1.000,2.000,3.000|F:300>")
    assert w.machine_position((1.0, 1.0, 1.0)) == (2.0, 3.0, 4.0) and w.feed == 300.0
    for bad in (
        "<Flying|MPos:0,0,0>",
        "<Idle|MPos:0,0,0|Zz:1>",
        "Idle|MPos:0,0,0",
        "<Idle|FS:0,0>",
        "<Run|MPos:-435.156,-150.000|FS:0,0>",
    ):
        with pytest.raises(ValueError):
            parse_status(bad)


# -- normal operation -----------------------------------------------------------------------
def test_connect_checks_version_and_settings(gantry, url):
    assert gantry.version.startswith("1.1")
    assert gantry.settings[130] == TRAVEL[0]
    info = gantry.probe()
    assert info["port"] == url and info["firmware"].startswith("Grbl 1.1") and info["state"] == "Alarm"
    assert info["homed"] is False and len(info["position_mm"]) == 3


def test_settings_that_do_not_match_the_config_are_refused(url):
    g = make(url, max_travel_mm=(500.0, 400.0, 150.0))
    with pytest.raises(DeviceRejected, match=r"\[gantry\].*\$130") as info:
        g.open()
    assert info.value.device == "gantry"


def test_move_before_homing_is_refused(gantry):
    with pytest.raises(MotionFault, match="not homed"):
        gantry.move_to(10, 10, 10)


def test_home_then_3x3_grid_each_arrival_confirmed(gantry, url):
    emu = board(url)
    gantry.home()
    assert gantry.homed and emu.homed
    visited = []
    for y in (50.0, 150.0, 250.0):
        for x in (100.0, 250.0, 400.0):
            pos = gantry.move_to(x, y, 20.0)
            assert pos == pytest.approx((x, y, 20.0), abs=0.01)
            pose = gantry.pose()
            assert pose["confirmed"] and (pose["x_mm"], pose["y_mm"]) == pytest.approx((x, y), abs=0.01)
            # the emulator's true position agrees (machine = stage - travel)
            assert emu.mpos == pytest.approx([x - TRAVEL[0], y - TRAVEL[1], 20.0 - TRAVEL[2]], abs=1e-6)
            visited.append(pos)
    assert len(visited) == 9 and gantry.moves == 9
    # every move was drained with G4 P0 and confirmed from status: a G4 P0 follows each G1
    g1 = [i for i, c in enumerate(emu.commands) if c.startswith("G53 G1")]
    assert all(emu.commands[i + 1] == "G4 P0" for i in g1)


def test_feed_hold_and_resume_mid_move(gantry, url):
    emu = board(url)
    gantry.home()
    gantry.move_to(0, 0, 0)
    t, out = start_move(gantry, 500.0, 300.0, 0.0)
    eventually(lambda: moving(emu), 3.0, "the move to start")
    gantry.feed_hold()
    eventually(lambda: emu.state == "Hold:0", 3.0, "the hold to complete")
    held_at = list(emu.mpos)
    assert 0 < held_at[0] + TRAVEL[0] < 500.0  # stopped part-way
    eventually(lambda: gantry.status is not None and gantry.status.state == "Hold", 2.0, "a Hold status")
    assert t.is_alive()  # the driver waits through the hold (the hold does not eat its deadline)
    assert emu.current_position() == held_at
    gantry.resume()
    out = finish(t, out)
    assert "exc" not in out, out
    assert out["pos"] == pytest.approx((500.0, 300.0, 0.0), abs=0.01)


def test_jog_and_jog_cancel(gantry, url):
    emu = board(url)
    gantry.home()
    gantry.move_to(100, 100, 0)
    gantry.jog(dx=300.0, feed_mm_min=3000.0)
    eventually(lambda: emu.state == "Jog", 2.0, "jog to start")
    gantry.jog_cancel()
    eventually(lambda: emu.state == "Idle", 2.0, "jog cancel to end in Idle")
    x = gantry.position()[0]
    assert 100.0 < x < 400.0
    with pytest.raises(LimitError):
        gantry.jog(dx=1000.0)


def test_character_counting_never_overflows_the_rx_buffer(gantry, url):
    emu = board(url)
    gantry.home()
    lines = [f"G53 G1 X{-300 - (i % 7):.3f} Y{-200 - (i % 5):.3f} F60000.0" for i in range(40)]
    gantry.stream(lines, timeout=5.0)
    assert emu.overflows == 0 and emu.max_rx_used <= 127
    assert emu.max_rx_used > 60  # the stream really did keep the buffer busy


def test_soft_limits_are_checked_before_sending(gantry, url):
    emu = board(url)
    gantry.home()
    sent = len(emu.commands)
    with pytest.raises(LimitError, match=r"\[gantry\].*outside the soft limits"):
        gantry.move_to(700.0, 0, 0)
    assert len(emu.commands) == sent


def test_grbl_soft_limit_alarm_is_a_limit_error_and_motion_fault(url):
    g = make(url, soft_limits_mm=((0, 800), (0, 400), (0, 150)), allow_unlock=True)
    g.open()
    try:
        g.home()
        with pytest.raises(GrblSoftLimitAlarm) as info:
            g.move_to(700.0, 0, 0)
        assert isinstance(info.value, LimitError) and isinstance(info.value, MotionFault)
        assert info.value.code == 2 and "Soft limit" in str(info.value)
        g.recover()  # ALARM:2 keeps the position: with allow_unlock, reset + $X is enough
        assert "$X" in board(url).commands[-3:]
        assert g.move_to(10, 10, 10) == pytest.approx((10, 10, 10), abs=0.01)
    finally:
        g.close()


def test_work_position_reports_are_converted_with_wco(unique):
    # $10=0: GRBL reports WPos, and WCO only now and then; the driver must still confirm in machine terms
    url = f"grblsim://{unique('g')}?time_scale=0.01&s10=0&wco=-300,-200,-50"
    g = make(url)
    g.open()
    try:
        g.home()
        assert g.status.wpos is not None and g.status.mpos is None
        assert g.move_to(120.0, 80.0, 10.0) == pytest.approx((120.0, 80.0, 10.0), abs=0.01)
        assert board(url).mpos == pytest.approx([120 - 600, 80 - 400, 10 - 150])
    finally:
        g.close()


def test_unlock_only_when_allowed(gantry):
    with pytest.raises(DeviceRejected, match="allow_unlock"):
        gantry.unlock()


def test_check_reports_port_version_state_position(gantry, url):
    gantry.home()
    info = gantry.probe()
    assert info["state"] == "Idle" and info["homed"] and info["firmware"] == "Grbl 1.1h.20190825"
    assert info["position_mm"] == pytest.approx([600 - 1, 400 - 1, 150 - 1])  # pull-off from the + end


def test_over_a_real_tty(unique):
    with PtyBridge("grblsim", unique("pty"), GrblBoard, time_scale=0.01) as bridge:
        # like a UART without DTR auto-reset: the power-up banner went out before we opened the port
        eventually(lambda: bridge.board.booted, 2.0, "the board to boot")
        os.set_blocking(bridge.slave, False)
        eventually(lambda: _drained(bridge.slave), 2.0, "the banner to be drained")
        g = make(bridge.path, baudrate=115200)
        g.open()  # no banner: the driver soft-resets (0x18) and synchronises on the new banner
        assert any(b"\x18" in chunk for chunk in bridge.board.rx_log)
        try:
            g.home()
            assert g.move_to(20, 30, 40) == pytest.approx((20, 30, 40), abs=0.01)
        finally:
            g.safe()
            g.close()


def _drained(fd: int) -> bool:
    try:
        return b"Grbl 1.1h" in os.read(fd, 4096) or _drained(fd)
    except BlockingIOError:
        return False


# -- faults ---------------------------------------------------------------------------------
def test_alarm_mid_move_then_recover(gantry, url):
    emu = board(url)
    gantry.home()
    emu.faults.alarm_mid_move = 1  # hard limit
    with Timer() as t, pytest.raises(GrblAlarm) as info:
        gantry.move_to(500, 300, 100)
    assert t.elapsed < 2.0
    assert info.value.device == "gantry" and info.value.code == 1 and "Hard limit" in str(info.value)
    assert_stopped(emu)
    assert not gantry.homed and not gantry.pose()["confirmed"]
    with pytest.raises(GrblAlarm):  # faulted until recovered
        gantry.move_to(10, 10, 10)
    gantry.recover()  # reset + re-home (position was lost)
    assert gantry.homed
    assert gantry.move_to(250, 150, 50) == pytest.approx((250, 150, 50), abs=0.01)


def test_error_reply_mid_move(gantry, url):
    emu = board(url)
    gantry.home()
    emu.faults.error_next = 20
    with Timer() as t, pytest.raises(GrblError) as info:
        gantry.move_to(100, 100, 0)
    assert t.elapsed < 2.0
    assert info.value.code == 20 and "Unsupported or invalid g-code" in str(info.value)
    assert isinstance(info.value, DeviceRejected) and info.value.device == "gantry"
    assert_stopped(emu)
    assert gantry.move_to(100, 100, 0) == pytest.approx((100, 100, 0), abs=0.01)  # an error is not a fault


def test_garbled_error_code_fails_the_line_at_once(gantry, url):
    emu = board(url)
    gantry.home()
    real = emu.send_line
    emu.send_line = lambda text: real("error:2O" if text == "error:20" else text)  # a letter O for a 0
    emu.faults.error_next = 20
    with Timer() as t, pytest.raises(ProtocolError) as info:
        gantry.move_to(100, 100, 0)
    assert t.elapsed < 1.0 and info.value.device == "gantry" and "error:2O" in str(info.value)
    emu.send_line = real


def test_error_reply_mid_move_stops_the_machine(gantry, url):
    emu = board(url)
    gantry.home()
    emu.faults.error_mid_move = 33  # the G4 P0 waiting behind the motion fails while the gantry moves
    with Timer() as t, pytest.raises(GrblError) as info:
        gantry.move_to(500, 300, 0)
    assert t.elapsed < 2.0 and info.value.code == 33 and "Motion command target is invalid" in str(info.value)
    assert_stopped(emu)
    x = emu.mpos[0] + TRAVEL[0]
    assert 500 < x < 599  # held part-way from the home corner, not run on to the target
    assert gantry.homed  # hold, then reset at Hold:0: GRBL keeps the position
    assert gantry.move_to(100, 100, 0) == pytest.approx((100, 100, 0), abs=0.01)


def test_every_grbl_code_maps_to_a_typed_error_with_its_meaning():
    from agent.drivers.grbl import ALARM_MEANINGS, ERROR_MEANINGS, GrblJogLimit, grbl_alarm, grbl_error

    for code, meaning in ERROR_MEANINGS.items():
        exc = grbl_error("g", code, "G0 X1")
        assert isinstance(exc, DeviceRejected) and exc.code == code and meaning in str(exc)
        assert str(exc).startswith("[g] GRBL error:")
    assert isinstance(grbl_error("g", 15, "$J=X1"), (GrblJogLimit, LimitError))
    for code, meaning in ALARM_MEANINGS.items():
        exc = grbl_alarm("g", code)
        assert isinstance(exc, MotionFault) and exc.code == code and meaning in str(exc)
    assert isinstance(grbl_alarm("g", 2), LimitError)
    assert "unknown" in str(grbl_error("g", 99, "x")) and "unknown" in str(grbl_alarm("g", 99))


def test_silence(gantry, url):
    emu = board(url)
    gantry.home()
    emu.faults.silent = True
    with Timer() as t, pytest.raises(DeviceTimeout, match=r"\[gantry\]"):
        gantry.move_to(300, 200, 0)
    assert t.elapsed < 2.0
    gantry.safe()
    assert_stopped(emu)


def test_firmware_hangs_mid_move(gantry, url):
    emu = board(url)
    gantry.home()
    emu.faults.hang_mid_move = True
    with Timer() as t, pytest.raises(DeviceTimeout, match="no status report"):
        gantry.move_to(500, 300, 0)
    assert t.elapsed < 2.0
    assert_stopped(emu)  # the driver's feed hold + reset still reach a board that only stopped talking


@pytest.mark.parametrize("knob", ["garble_lines", "drop_bytes", "partial_lines"])
def test_corrupted_replies_mid_move(gantry, url, knob):
    emu = board(url)
    gantry.home()
    t, out = start_move(gantry, 500.0, 300.0, 0.0)
    eventually(lambda: moving(emu), 3.0, "the move to start")
    with Timer() as timer:
        setattr(emu.faults, knob, 1 if knob != "drop_bytes" else 12)
        out = finish(t, out)
    assert timer.elapsed < 2.0
    exc = out.get("exc")
    assert isinstance(exc, (ProtocolError, DeviceTimeout)), out
    assert exc.device == "gantry"
    gantry.safe()
    assert_stopped(emu)
    gantry.recover()  # reset, resync, re-home if the reset cost the position
    assert gantry.move_to(50, 50, 0) == pytest.approx((50, 50, 0), abs=0.01)


def test_late_banner_within_timeout(unique):
    url = f"grblsim://{unique('g')}?time_scale=0.01&late_banner_s=0.2"
    g = make(url, banner_timeout_s=1.0)
    g.open()
    assert g.version.startswith("1.1")
    g.close()


def test_banner_too_late_is_a_timeout(unique):
    url = f"grblsim://{unique('g')}?time_scale=0.01&late_banner_s=3"
    g = make(url, banner_timeout_s=0.2)
    with Timer() as t, pytest.raises(DeviceTimeout, match=r"\[gantry\] no GRBL banner"):
        g.open()
    assert t.elapsed < 1.5 and not g.link.is_open


def test_disconnect_mid_move_then_replug(url):
    g = make(url, reconnect="idle")
    g.open()
    emu = board(url)
    g.home()
    emu.faults.disconnect_mid_move = True
    with Timer() as t, pytest.raises(DeviceDisconnected) as info:
        g.move_to(500, 300, 0)
    assert t.elapsed < 2.0 and info.value.device == "gantry"
    assert emu.unplugged and emu.segment is None  # no power, no motion
    g.safe()  # must not raise with the port gone
    with pytest.raises(DeviceDisconnected):  # still unplugged: reconnect fails, reported
        g.move_to(10, 10, 10)
    emu.replug()
    # reconnect between moves is allowed by the policy, but the replugged board lost its position
    with pytest.raises(MotionFault, match="not homed"):
        g.move_to(10, 10, 10)
    g.home()
    assert g.move_to(10, 10, 10) == pytest.approx((10, 10, 10), abs=0.01)
    assert g.health()["reconnects"] >= 1
    g.close()


def test_disconnect_without_reconnect_policy_stays_faulted(gantry, url):
    emu = board(url)
    gantry.home()
    emu.unplug()
    emu.replug()
    with pytest.raises(DeviceDisconnected):
        eventually(lambda: not gantry.link.is_open, 2.0, "the loss to be seen")
        gantry.move_to(10, 10, 10)


def test_errors_always_name_the_device(gantry):
    with pytest.raises(DeviceError) as info:
        gantry.move_to(-5, 0, 0)
    assert str(info.value).startswith("[gantry]")


def test_parser_state_and_messages(gantry, url):
    gantry.home()
    modes = gantry.parser_state()
    assert "G21" in modes and "G90" in modes and "G54" in modes
    assert "'$H'|'$X' to unlock" in list(gantry.messages)


def test_move_timeout_comes_from_the_physics(url):
    g = make(url, timeout_margin_s=0.05, timeout_factor=1.3)  # barely more than the kinematics need
    g.open()
    try:
        g.home()
        t = g.estimate_move_s((0, 0, 0), (500.0, 300.0, 0.0), 6000.0) * 0.01
        with Timer() as timer:
            g.move_to(500.0, 300.0, 0.0)
        assert t < timer.elapsed < t * 1.3 + 0.05 + 0.1  # the estimate is close to what GRBL really took
        sent = len(board(url).commands)
        with pytest.raises(DeviceTimeout, match="nothing was sent"):
            g.move_to(0.0, 0.0, 0.0, timeout=t / 10)
        assert len(board(url).commands) == sent
    finally:
        g.close()
