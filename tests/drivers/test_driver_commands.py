"""The commands each driver registers (``commands()``), run through their specs against the emulators:
MCU gantry and turntable alarm recovery, jog, hold; the IR turntable's hand calibration by marks."""

from __future__ import annotations

import threading

import pytest
from pydantic import ValidationError

from agent.drivers.base import Commandable, JogArgs, NoCommandArgs
from agent.drivers.fake_firmware import board
from agent.drivers.fake_firmware.ir import wait_for_mark
from agent.errors import MotionFault
from tests.drivers.test_ir_turntable import make as make_ir
from tests.drivers.test_mcu import make_gantry, make_table


def run(dev, name: str, **args):
    spec = {s.name: s for s in dev.commands()}[name]
    return spec.run(spec.args.model_validate(args))


def test_argument_models_are_strict_finite_and_bounded():
    with pytest.raises(ValidationError):
        JogArgs.model_validate({"dx": "1"})
    with pytest.raises(ValidationError):
        JogArgs.model_validate({"dx": float("nan")})
    with pytest.raises(ValidationError):
        JogArgs.model_validate({"dx": 6000.0})
    with pytest.raises(ValidationError):
        NoCommandArgs.model_validate({"x": 1})


def test_mcu_gantry_alarm_cleared_by_its_home_command_then_jog(unique):
    url = f"mcusim://{unique('g')}?board=gantry&time_scale=0.01"
    g = make_gantry(url)
    g.open()
    assert isinstance(g, Commandable)
    assert {s.name for s in g.commands()} == {
        "recover", "unlock", "home", "jog", "jog_cancel", "feed_hold", "resume"
    }  # fmt: skip
    g.home()
    emu = board(url)
    emu.faults.alarm_mid_move = 1
    with pytest.raises(MotionFault, match="ALARM 1"):
        g.move_to(400.0, 300.0, 100.0)
    health = g.health()
    assert health["alarm"] == 1 and health["alarm_text"] == "limit switch hit"
    assert health["clear_with"] == ["unlock", "home", "recover"]
    run(g, "home")  # CLEAR first, then HOME
    assert g.alarm is None and g.homed and g.health()["clear_with"] == []
    start = g.position()
    run(g, "jog", dx=20.0, dz=5.0)
    assert g.position() == pytest.approx((start[0] + 20.0, start[1], start[2] + 5.0), abs=0.01)
    g.close()


def test_mcu_gantry_feed_hold_and_resume_commands_mid_move(unique):
    url = f"mcusim://{unique('g')}?board=gantry&time_scale=0.01"
    g = make_gantry(url)
    g.open()
    g.home()
    emu = board(url)
    result: dict = {}

    def move() -> None:
        try:
            result["pos"] = g.move_to(300.0, 300.0, 100.0)
        except Exception as exc:
            result["error"] = exc

    th = threading.Thread(target=move)
    th.start()
    from tests.drivers.conftest import eventually

    eventually(lambda: emu.segment is not None, 3.0, "the move to start")
    run(g, "feed_hold")
    eventually(lambda: g.status().get("state") == "hold", 3.0, "the hold")
    run(g, "resume")
    th.join(10.0)
    assert "error" not in result, result
    assert result["pos"] == pytest.approx((300.0, 300.0, 100.0), abs=0.01)
    g.close()


def test_mcu_turntable_recover_command_after_an_alarm(unique):
    url = f"mcusim://{unique('t')}?board=turntable&time_scale=0.01"
    t = make_table(url)
    t.open()
    board(url).faults.alarm_mid_move = 2
    with pytest.raises(MotionFault):
        t.rotate_to(180.0)
    assert t.health()["clear_with"] == ["unlock", "home", "recover"]
    run(t, "recover")
    assert t.alarm is None
    assert t.rotate_to(10.0) == pytest.approx(10.0, abs=0.2)
    t.close()


def test_ir_turntable_calibrate_command_by_two_marks(unique):
    url = f"irsim://{unique('ir')}?time_scale=0.05"
    t = make_ir(url, speed_dps=9.0, time_scale=0.05)  # a wrong guess: the table turns at 12 deg/s
    t.open()
    emu = board(url)

    def operator() -> None:  # presses "mark" each time the mark passes the pointer
        for _ in range(2):
            if wait_for_mark(emu, 10.0) is not None:
                run(t, "mark")

    presser = threading.Thread(target=operator)
    presser.start()
    out = run(t, "calibrate", timeout_s=10.0)
    presser.join(5.0)
    assert out["speed_dps"] == pytest.approx(12.0, rel=0.03)
    assert not emu.running
    t.close()
