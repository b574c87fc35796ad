"""PhenoRig MCU protocol: framing, and the gantry / turntable / sensor drivers against the emulated boards."""

from __future__ import annotations

import threading

import pytest

from agent.drivers.fake_firmware import board
from agent.drivers.mcu_gantry import McuAlarm, McuGantry, McuGantryOptions
from agent.drivers.mcu_protocol import UNKNOWN_ALARM, McuError, crc8, decode, encode, request_body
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

TRAVEL = (500.0, 500.0, 200.0)


# -- framing --------------------------------------------------------------------------------
def test_crc8_is_crc8_smbus():
    assert crc8(b"123456789") == 0xF4  # the CRC-8/SMBUS check value
    assert crc8(b"") == 0


def test_frames_round_trip_and_defects_are_refused():
    raw = encode(request_body(7, "MOVE", {"x": 1.5, "y": 2, "z": None, "f": 3000.0}))
    assert raw.startswith(b"7 MOVE x=1.5 y=2 f=3000*") and raw.endswith(b"\n")
    frame = decode(raw[:-1])
    assert (frame.rid, frame.word, frame.args) == (7, "MOVE", {"x": "1.5", "y": "2", "f": "3000"})
    ev = decode(encode("! ALARM code=1 text=limit_switch")[:-1])
    assert ev.rid is None and ev.args["code"] == "1"
    err = decode(encode("9 ERR 5 not_homed")[:-1])
    assert err.positional == ["5", "not_homed"]
    body = raw[:-1]
    for bad in (body[:-1], body.replace(b"x=1.5", b"x=1.6"), b"7 MOVE x=1", body.replace(b"7 ", b"q ")):
        with pytest.raises(ValueError):
            decode(bad)


# -- gantry ---------------------------------------------------------------------------------
def make_gantry(url: str, **over: object) -> McuGantry:
    opts = dict(
        port=url,
        travel_mm=TRAVEL,
        time_scale=0.01,
        status_poll_s=0.01,
        reply_timeout_s=0.3,
        hello_timeout_s=1.0,
        timeout_margin_s=1.0,
        feed_mm_min=6000.0,
    )
    opts.update(over)
    return McuGantry("stage", McuGantryOptions(**opts))


@pytest.fixture
def gurl(unique) -> str:
    return f"mcusim://{unique('m')}?board=gantry&time_scale=0.01"


@pytest.fixture
def gantry(gurl):
    g = make_gantry(gurl)
    g.open()
    yield g
    g.safe()
    g.close()


def assert_stopped(emu) -> None:
    eventually(
        lambda: emu.segment is None and emu.hold_segment is None and emu.state in ("idle", "alarm"),
        3.0,
        "the gantry to stop",
    )


def start_move(g, *target):
    out: dict = {}

    def run() -> None:
        try:
            out["pos"] = g.move_to(*target)
        except Exception as exc:
            out["exc"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def finish(t, out, timeout=5.0):
    t.join(timeout)
    assert not t.is_alive(), "move_to did not return"
    return out


def test_gantry_hello_config_and_probe(gantry, gurl):
    assert gantry.client.hello["board"] == "gantry" and gantry.client.hello["proto"] == "1"
    info = gantry.probe()
    assert info["port"] == gurl and info["firmware"] == "1.3.0" and info["state"] == "idle"
    assert info["position_mm"] == [0.0, 0.0, 0.0] and info["homed"] is False


def test_wrong_board_kind_is_refused(unique):
    url = f"mcusim://{unique('m')}?board=sensor&time_scale=0.01"
    g = make_gantry(url)
    with pytest.raises(DeviceRejected, match=r"\[stage\].*'sensor'"):
        g.open()


def test_travel_mismatch_is_refused(gurl):
    g = make_gantry(gurl, travel_mm=(400.0, 500.0, 200.0))
    with pytest.raises(DeviceRejected, match="travel"):
        g.open()


def test_home_then_3x3_grid_each_arrival_confirmed(gantry, gurl):
    emu = board(gurl)
    with pytest.raises(MotionFault, match="not homed"):
        gantry.move_to(10, 10, 10)
    gantry.home()
    for y in (100.0, 250.0, 400.0):
        for x in (100.0, 250.0, 400.0):
            assert gantry.move_to(x, y, 50.0) == pytest.approx((x, y, 50.0), abs=0.01)
            assert gantry.pose()["confirmed"] and emu.pos == pytest.approx([x, y, 50.0])
    assert gantry.moves == 9
    assert emu.requests.count("MOVE") == 9


def test_feed_hold_and_resume_mid_move(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    t, out = start_move(gantry, 450.0, 450.0, 0.0)
    eventually(lambda: emu.segment is not None, 3.0, "the move to start")
    gantry.feed_hold()
    eventually(lambda: emu.state == "hold" and emu.hold_segment is None, 3.0, "the hold to complete")
    held = list(emu.pos)
    assert 0 < held[0] < 450.0 and t.is_alive()
    gantry.resume()
    out = finish(t, out)
    assert "exc" not in out, out
    assert out["pos"] == pytest.approx((450.0, 450.0, 0.0), abs=0.01)


def test_soft_limits_checked_before_sending(gantry, gurl):
    gantry.home()
    n = len(board(gurl).requests)
    with pytest.raises(LimitError, match=r"\[stage\]"):
        gantry.move_to(0, 600, 0)
    assert "MOVE" not in board(gurl).requests[n:]


def test_board_range_error_is_rejected(gurl):
    g = make_gantry(gurl, soft_limits_mm=((0, 900), (0, 500), (0, 200)))
    g.open()
    g.home()
    with pytest.raises(McuError) as info:
        g.move_to(800, 0, 0)
    assert (
        info.value.code == 6 and "out of range" in str(info.value) and isinstance(info.value, DeviceRejected)
    )
    g.close()


def test_alarm_mid_move_then_recover(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.faults.alarm_mid_move = 1
    with Timer() as t, pytest.raises(McuAlarm) as info:
        gantry.move_to(400, 400, 100)
    assert t.elapsed < 2.0 and info.value.code == 1 and "limit switch" in str(info.value)
    assert info.value.device == "stage" and isinstance(info.value, MotionFault)
    assert_stopped(emu)
    with pytest.raises(McuAlarm):
        gantry.move_to(10, 10, 10)
    gantry.recover()
    assert gantry.move_to(200, 200, 20) == pytest.approx((200, 200, 20), abs=0.01)


def test_error_reply(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.faults.error_next = 10
    with pytest.raises(McuError) as info:
        gantry.move_to(100, 100, 0)
    assert info.value.code == 10 and "hardware fault" in str(info.value)
    assert_stopped(emu)
    assert gantry.move_to(100, 100, 0) == pytest.approx((100, 100, 0), abs=0.01)


def test_error_reply_mid_move_stops_the_gantry(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.faults.error_mid_move = 10
    with Timer() as t, pytest.raises(McuError) as info:
        gantry.move_to(450, 450, 0)
    assert t.elapsed < 2.0 and info.value.code == 10 and info.value.device == "stage"
    assert_stopped(emu)
    assert 0 < emu.pos[0] < 450  # stopped part-way
    assert gantry.move_to(100, 100, 0) == pytest.approx((100, 100, 0), abs=0.01)


def test_silence(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.faults.silent = True
    with Timer() as t, pytest.raises(DeviceTimeout, match=r"\[stage\] no reply"):
        gantry.move_to(300, 300, 0)
    assert t.elapsed < 2.0
    assert_stopped(emu)  # the STOP the driver sent still reached the board


def test_hang_mid_move(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.faults.hang_mid_move = True
    with Timer() as t, pytest.raises(DeviceTimeout):
        gantry.move_to(450, 450, 0)
    assert t.elapsed < 2.0
    assert_stopped(emu)


@pytest.mark.parametrize("knob", ["garble_lines", "drop_bytes", "partial_lines"])
def test_corrupted_replies_mid_move(gantry, gurl, knob):
    emu = board(gurl)
    gantry.home()
    t, out = start_move(gantry, 450.0, 450.0, 0.0)
    eventually(lambda: emu.segment is not None, 3.0, "the move to start")
    with Timer() as timer:
        setattr(emu.faults, knob, 1 if knob != "drop_bytes" else 4)
        out = finish(t, out)
    assert timer.elapsed < 2.0
    exc = out.get("exc")
    assert isinstance(exc, (ProtocolError, DeviceTimeout)) and exc.device == "stage", out
    assert_stopped(emu)
    gantry.home()  # the link resynchronises on the next good frame
    assert gantry.move_to(50, 50, 0) == pytest.approx((50, 50, 0), abs=0.01)


@pytest.mark.parametrize("pos", ["72.72.689", "1.0,2.0", "nan,0,0", "inf,1,2", "1,,2"])
def test_status_with_a_garbled_position_is_a_protocol_error(gantry, gurl, pos):
    # A frame whose bytes were lost can still pass its CRC-8 (1 in 256): the driver must type the fault.
    emu = board(gurl)
    real = emu.handle

    def garbled(verb, args, rid):
        reply = real(verb, args, rid)
        return {**reply, "pos": pos} if verb == "STATUS" else reply

    emu.handle = garbled
    with pytest.raises(ProtocolError) as info:
        gantry.status()
    assert info.value.device == "stage" and "pos" in str(info.value)
    emu.handle = real
    assert gantry.status()["state"] == "idle"  # the next good reply is read again


def test_alarm_whose_code_is_garbled_is_still_an_alarm(gantry, gurl):
    emu = board(gurl)
    emu.event("ALARM", code="1x")  # passed its CRC, lost its code
    eventually(lambda: gantry.alarm == UNKNOWN_ALARM, 2.0, "the alarm to be recorded")
    assert gantry.health()["alarm_text"] == "unknown alarm"


def test_late_hello(unique):
    url = f"mcusim://{unique('m')}?board=gantry&time_scale=0.01&late_banner_s=0.3"
    g = make_gantry(url, hello_timeout_s=2.0)
    with Timer() as t:
        g.open()
    assert t.elapsed >= 0.25 and g.client.hello["fw"] == "1.3.0"
    g.close()


def test_hello_too_late_is_a_timeout(unique):
    url = f"mcusim://{unique('m')}?board=gantry&time_scale=0.01&late_banner_s=5"
    g = make_gantry(url, hello_timeout_s=0.5)
    with Timer() as t, pytest.raises(DeviceTimeout, match=r"\[stage\] no HELLO"):
        g.open()
    assert t.elapsed < 2.0 and not g.link.is_open


def test_disconnect_mid_move_then_replug(gurl):
    g = make_gantry(gurl, reconnect="idle")
    g.open()
    emu = board(gurl)
    g.home()
    emu.faults.disconnect_mid_move = True
    with Timer() as t, pytest.raises(DeviceDisconnected) as info:
        g.move_to(450, 450, 0)
    assert t.elapsed < 2.0 and info.value.device == "stage"
    assert emu.unplugged and emu.segment is None
    g.safe()
    with pytest.raises(DeviceDisconnected):
        g.move_to(10, 10, 10)
    emu.replug()
    with pytest.raises(MotionFault, match="not homed"):  # power loss: position gone
        g.move_to(10, 10, 10)
    g.home()
    assert g.move_to(10, 10, 10) == pytest.approx((10, 10, 10), abs=0.01)
    g.close()


def test_disconnect_without_reconnect_stays_faulted(gantry, gurl):
    emu = board(gurl)
    gantry.home()
    emu.unplug()
    emu.replug()
    eventually(lambda: not gantry.link.is_open, 2.0, "the loss to be seen")
    with pytest.raises(DeviceDisconnected):
        gantry.move_to(10, 10, 10)


def test_errors_name_the_device(gantry):
    with pytest.raises(DeviceError) as info:
        gantry.move_to(1, 1, 1)
    assert str(info.value).startswith("[stage]")


# -- stepper turntable ----------------------------------------------------------------------
from agent.drivers.mcu_sensor import McuEnvironmentSensor, McuSensorOptions  # noqa: E402
from agent.drivers.mcu_turntable import McuTurntable, McuTurntableOptions  # noqa: E402


def make_table(url: str, **over: object) -> McuTurntable:
    opts = dict(
        port=url,
        steps_per_rev=200,
        microstepping=16,
        time_scale=0.01,
        status_poll_s=0.01,
        reply_timeout_s=0.3,
        hello_timeout_s=1.0,
        timeout_margin_s=1.0,
    )
    opts.update(over)
    return McuTurntable("table", McuTurntableOptions(**opts))


@pytest.fixture
def turl(unique) -> str:
    return f"mcusim://{unique('t')}?board=turntable&time_scale=0.01"


@pytest.fixture
def table(turl):
    t = make_table(turl)
    t.open()
    yield t
    t.safe()
    t.close()


def test_turntable_homes_to_index_and_steps_closed_loop(table, turl):
    emu = board(turl)
    table.home()
    assert table.indexed and emu.offset == 0
    for k in range(1, 9):
        assert table.rotate_to(45.0 * k % 360) == pytest.approx(45.0 * k % 360, abs=1e-9)
        assert emu.pos == pytest.approx(400 * k)  # 3200 microsteps per turn, forward only
    pose = table.pose()
    assert pose["turntable_deg"] == 0.0 and pose["turntable_uncertainty_deg"] == pytest.approx(360 / 3200 / 2)
    info = table.probe()
    assert info["firmware"] == "1.3.0" and info["indexed"] is True and info["port"] == turl


def test_turntable_config_mismatch(turl):
    with pytest.raises(DeviceRejected, match="microstep 16 != 8"):
        make_table(turl, microstepping=8).open()


def test_turntable_without_index_cannot_home_to_one(unique):
    url = f"mcusim://{unique('t')}?board=turntable&time_scale=0.01&index=0"
    t = make_table(url, has_index=False)
    t.open()
    t.rotate_to(90.0)
    t.home()  # no index: back to the power-up zero
    assert t.angle() == 0.0 and board(url).pos == pytest.approx(3200)  # forward to 360
    t.close()


def test_turntable_missed_steps_are_a_motion_fault(unique):
    url = f"mcusim://{unique('t')}?board=turntable&time_scale=0.01&slip=5"
    t = make_table(url)
    t.open()
    with pytest.raises(MotionFault, match="5 microsteps missed"):
        t.rotate_to(90.0)
    t.close()


def test_turntable_alarm_mid_move(table, turl):
    emu = board(turl)
    emu.faults.alarm_mid_move = 2
    with Timer() as t, pytest.raises(MotionFault, match=r"\[table\].*ALARM 2"):
        table.rotate_to(180.0)
    assert t.elapsed < 2.0 and emu.segment is None
    with pytest.raises(MotionFault):
        table.rotate_to(10.0)
    table.clear_alarm()
    table.home()
    assert table.rotate_to(10.0) == pytest.approx(10.0, abs=0.2)


@pytest.mark.parametrize(
    "knob,value",
    [("silent", True), ("hang_mid_move", True), ("garble_lines", 1), ("partial_lines", 1), ("drop_bytes", 4)],
)
def test_turntable_wire_faults(table, turl, knob, value):
    emu = board(turl)
    table.home()
    setattr(emu.faults, knob, value)
    with Timer() as t, pytest.raises((DeviceTimeout, ProtocolError)) as info:
        table.rotate_to(270.0)
    assert t.elapsed < 2.0 and info.value.device == "table"
    eventually(lambda: emu.segment is None, 2.0, "the table to stop")


def test_turntable_disconnect_mid_move(table, turl):
    emu = board(turl)
    emu.faults.disconnect_mid_move = True
    with Timer() as t, pytest.raises(DeviceDisconnected):
        table.rotate_to(270.0)
    assert t.elapsed < 2.0 and emu.segment is None
    table.safe()


def test_turntable_error_reply(table, turl):
    board(turl).faults.error_next = 4
    with pytest.raises(McuError, match="busy"):
        table.rotate_to(90.0)


# -- environment sensor ---------------------------------------------------------------------
def make_sensor(url: str, **over: object) -> McuEnvironmentSensor:
    opts = dict(port=url, reply_timeout_s=0.3, hello_timeout_s=1.0)
    opts.update(over)
    return McuEnvironmentSensor("air", McuSensorOptions(**opts))


def test_sensor_reads_and_reconnects_between_reads(unique):
    url = f"mcusim://{unique('a')}?board=sensor&air_c=24.0&rh=61&lux=1500"
    s = make_sensor(url)
    s.open()
    r = s.read()
    assert r["air_temperature_c"] == pytest.approx(24.0, abs=0.1)
    assert (r["relative_humidity_pct"], r["illuminance_lux"]) == (61.0, 1500.0)
    emu = board(url)
    emu.unplug()
    eventually(lambda: not s.link.is_open, 2.0, "the loss to be seen")
    with pytest.raises(DeviceDisconnected):
        s.read()
    emu.replug()
    assert s.read()["air_temperature_c"] == pytest.approx(24.0, abs=0.1)  # reconnect = "idle" by default
    assert s.probe()["reading"]["illuminance_lux"] == 1500.0
    s.close()


@pytest.mark.parametrize(
    "knob,value", [("silent", True), ("garble_lines", 1), ("partial_lines", 1), ("error_next", 10)]
)
def test_sensor_faults(unique, knob, value):
    url = f"mcusim://{unique('a')}?board=sensor"
    s = make_sensor(url)
    s.open()
    setattr(board(url).faults, knob, value)
    with Timer() as t, pytest.raises((DeviceTimeout, ProtocolError, McuError)) as info:
        s.read()
    assert t.elapsed < 1.0 and info.value.device == "air"
    s.close()


@pytest.mark.parametrize("reading", ["lux=nan", "lux=-5", "rh=inf", "air_c=nan"])
def test_sensor_reading_that_is_not_a_finite_physical_number_is_refused(unique, reading):
    url = f"mcusim://{unique('a')}?board=sensor&{reading}"
    s = make_sensor(url)
    s.open()
    with pytest.raises(ProtocolError) as info:
        s.read()
    assert info.value.device == "air" and s.last is None  # nothing half-read is kept
    s.close()


@pytest.mark.parametrize("field,value", [("pos", "12.5"), ("enc", "nan"), ("pos", "3,4")])
def test_turntable_status_with_a_garbled_count_is_a_protocol_error(table, turl, field, value):
    emu = board(turl)
    real = emu.handle

    def garbled(verb, args, rid):
        reply = real(verb, args, rid)
        return {**reply, field: value} if verb == "STATUS" else reply

    emu.handle = garbled
    with pytest.raises(ProtocolError) as info:
        table.probe_state()
    assert info.value.device == "table" and field in str(info.value)
    emu.handle = real
    table.probe_state()
