"""IR-remote turntable through the emulated USB-TTL IR module: open-loop angles, calibration, faults."""

from __future__ import annotations

import pytest

from agent.drivers.fake_firmware import board
from agent.drivers.fake_firmware.ir import wait_for_mark
from agent.drivers.ir_turntable import IrTurntable, IrTurntableOptions
from agent.errors import DeviceDisconnected, DeviceTimeout, MotionFault, ProtocolError
from tests.drivers.conftest import Timer, eventually

CODES = {"start": 0x45, "stop": 0x46, "reverse": 0x47, "speed": 0x18}  # speed level 2 = 12 deg/s


def make(url: str, **over: object) -> IrTurntable:
    opts = dict(
        port=url,
        address=0x00FF,
        codes=CODES,
        speed_dps=12.0,
        settle_s=0.2,
        time_scale=0.01,
        ack_timeout_s=0.2,
        speed_uncertainty=0.01,
        timing_jitter_s=0.01,
    )
    opts.update(over)
    return IrTurntable("table", IrTurntableOptions(**opts))


@pytest.fixture
def url(unique) -> str:
    return f"irsim://{unique('ir')}?time_scale=0.01"


@pytest.fixture
def table(url):
    t = make(url)
    t.open()
    yield t
    t.close()


def test_frames_and_acknowledgement(table, url):
    emu = board(url)
    assert emu.frames[:2] == [bytes.fromhex("a1f100ff46"), bytes.fromhex("a1f100ff18")]  # stop, speed
    assert table.acks == 2 and emu.level == 1


def test_open_loop_rotation_tracks_the_true_angle(unique):
    # a gentler time scale: host scheduling jitter (ms) must stay small against the table's motion
    url = f"irsim://{unique('ir')}?time_scale=0.1"
    table = make(url, time_scale=0.1)
    table.open()
    emu = board(url)
    for k in range(1, 5):
        reached = table.rotate_to(45.0 * k)
        assert reached == pytest.approx(45.0 * k, abs=2.0)  # late stops (host scheduling) overshoot a little
        assert not emu.running
        # but the recorded angle is what the table really did: the time between start and stop
        assert emu.true_angle() == pytest.approx(table.commanded, abs=0.3)
    pose = table.pose()
    assert pose["turntable_deg"] == pytest.approx(180.0, abs=2.0)
    # four 45 deg moves at 1 % speed error and 0.01 s jitter at 12 deg/s
    expected = (4 * ((45 * 0.01) ** 2 + (0.01 * 12) ** 2)) ** 0.5
    assert pose["turntable_uncertainty_deg"] == pytest.approx(expected, rel=0.05)
    table.close()


def test_calibration_times_a_full_turn(unique):
    # a full turn of 1.5 s (time scale 0.05): a loaded host's few ms of scheduling delay stay < 1 %
    url = f"irsim://{unique('ir')}?time_scale=0.05"
    t = make(url, speed_dps=9.0, time_scale=0.05)  # a wrong guess: the table really turns at 12 deg/s
    t.open()
    emu = board(url)
    speed = t.calibrate_full_turn(lambda timeout: wait_for_mark(emu, timeout), timeout=10.0)
    assert speed == pytest.approx(12.0, rel=0.03)
    assert not emu.running and t.pose()["turntable_uncertainty_deg"] == 0.0
    t.close()


def test_wrong_address_codes_do_nothing(url):
    t = make(url, address=0x1234)
    t.open()
    t.rotate_to(90.0)
    assert board(url).true_angle() == 0.0  # the table ignored another remote's codes
    t.close()


def test_silent_module_is_a_timeout_and_table_stopped(table, url):
    emu = board(url)
    emu.faults.silent = True
    with Timer() as t, pytest.raises(DeviceTimeout, match=r"\[table\] no acknowledgement"):
        table.rotate_to(90.0)
    assert t.elapsed < 2.0
    assert not emu.running  # the module still sent the start, but the driver's stop reached it too


@pytest.mark.parametrize("knob", ["garble_lines", "drop_bytes", "partial_lines"])
def test_bad_acknowledgement_at_start(table, url, knob):
    emu = board(url)
    setattr(emu.faults, knob, 1)
    with Timer() as t, pytest.raises((ProtocolError, DeviceTimeout)) as info:
        table.rotate_to(90.0)
    assert t.elapsed < 2.0 and info.value.device == "table"
    table.safe()
    assert not emu.running


def test_lost_stop_ack_is_retried(table, url):
    emu = board(url)
    table.rotate_to(10.0)
    acks = table.acks
    emu.faults.drop_bytes = 1  # the next acknowledgement is lost: the stop is sent again
    t_before = len(emu.frames)
    emu.faults.drop_bytes = 0
    table.rotate_to(20.0)
    assert table.acks == acks + 2 and len(emu.frames) == t_before + 2


def test_disconnect_mid_rotation_is_reported(table, url):
    emu = board(url)
    import threading

    out = {}

    def run():
        try:
            table.rotate_to(300.0)
        except Exception as exc:
            out["exc"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    eventually(lambda: emu.running, 2.0, "the rotation to start")
    with Timer() as t:
        emu.unplug()
        table.stop()
        th.join(3.0)
    assert t.elapsed < 2.0 and not th.is_alive()
    assert isinstance(out.get("exc"), MotionFault) and "could not stop" in str(out["exc"])
    assert isinstance(out["exc"].__cause__, DeviceDisconnected)
    assert not emu.running  # a dead module cannot send stop; the emulated table stops on power loss
    table.safe()  # never raises


def test_abort_stops_mid_rotation(table, url):
    emu = board(url)
    import threading

    out = {}
    th = threading.Thread(
        target=lambda: out.setdefault("r", _catch(lambda: table.rotate_to(350.0))), daemon=True
    )
    th.start()
    eventually(lambda: emu.running, 2.0, "the rotation to start")
    table.stop()
    th.join(3.0)
    assert isinstance(out["r"], MotionFault) and "stopped at" in str(out["r"])
    assert not emu.running
    assert table.angle() == pytest.approx(emu.true_angle(), abs=2.0)


def _catch(fn):
    try:
        return fn()
    except Exception as exc:
        return exc
