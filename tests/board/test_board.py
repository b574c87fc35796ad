"""Field health read from a fake sysfs tree, and schedules held while the clock is not synchronised."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

from agent.board import BoardMonitor, clock_synchronised, cpu_temperatures, pi_throttling
from agent.capture.plans import Schedule
from agent.capture.schedule import Scheduler


def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


def _pi_tree(root: Path) -> None:
    _write(root, "class/thermal/thermal_zone0/temp", "83250")
    _write(root, "class/thermal/thermal_zone0/type", "cpu-thermal")
    _write(root, "devices/platform/soc/soc:firmware/get_throttled", "0x50005")
    for cpu in range(4):
        _write(root, f"devices/system/cpu/cpu{cpu}/cpufreq/scaling_cur_freq", "600000")
        _write(root, f"devices/system/cpu/cpu{cpu}/cpufreq/cpuinfo_max_freq", "1800000")
    _write(root, "bus/usb/devices/1-1.2/idVendor", "2341")
    _write(root, "bus/usb/devices/1-1.2/idProduct", "0043")
    _write(root, "bus/usb/devices/1-1.2/serial", "85736323838351F0E1E1")
    _write(root, "bus/usb/devices/1-1.2:1.0/idVendor", "ignored-interface")


def test_pi_readings(tmp_path):
    _pi_tree(tmp_path)
    assert cpu_temperatures(tmp_path) == {"cpu-thermal": 83.25}
    thr = pi_throttling(tmp_path)
    assert thr["now"] == ["under-voltage", "throttled"]
    assert thr["since_boot"] == ["under-voltage", "throttled"]
    mon = BoardMonitor(tmp_path, sys_root=tmp_path, clock_source=lambda: True)
    status, events = mon.sample()
    assert status["cpu_temp_c"] == 83.25 and status["cpu_freq_ratio"] == round(600 / 1800, 3)
    assert status["usb_devices"] == 1 and events == []
    assert status["storage_free_mb"] > 0
    assert any("CPU at 83" in w for w in status["warnings"])
    assert any("throttling: under-voltage, throttled" in w for w in status["warnings"])


def test_missing_nodes_are_none_not_errors(tmp_path):
    mon = BoardMonitor(tmp_path, sys_root=tmp_path / "nothing", clock_source=lambda: None)
    status, events = mon.sample()
    assert status["cpu_temp_c"] is None and status["throttling"] is None and status["cpu_freq_ratio"] is None
    assert status["clock_synchronised"] is None and status["warnings"] == [] and events == []
    assert mon.clock_hold() is None  # unknown is not "wrong": only a kernel that says unsynchronised holds


def test_usb_reenumeration_and_clock_events(tmp_path):
    _pi_tree(tmp_path)
    synced = {"ok": False}
    mon = BoardMonitor(tmp_path, sys_root=tmp_path, clock_source=lambda: synced["ok"])
    assert "not synchronised" in mon.clock_hold()
    # the Arduino drops off the bus and comes back on another port (a re-enumeration)
    moved = tmp_path / "bus/usb/devices/1-1.2"
    moved.rename(tmp_path / "bus/usb/devices/1-1.3")
    synced["ok"] = True
    _, events = mon.sample()
    assert all(e["type"] == "board" and e["time_ns"] > 0 for e in events)
    kinds = {(e["kind"], e.get("bus_path")) for e in events}
    assert ("usb_removed", "1-1.2") in kinds and ("usb_added", "1-1.3") in kinds
    assert any(e["kind"] == "clock" and e["synchronised"] is True for e in events)
    assert mon.clock_hold() is None


def test_kernel_clock_flag_is_readable():
    assert clock_synchronised() in (True, False)


def test_schedules_hold_until_the_clock_is_synchronised(tmp_path):
    spec = Schedule(kind="schedule", plan="sweep", every_min=30, window_start="00:00", window_end="23:59")
    started: list[str] = []
    held = {"why": "system clock not synchronised"}

    def start_plan(plan, params):
        started.append(plan)
        return {"run_id": f"r{len(started)}"}

    sched = Scheduler(
        {"s": spec},
        tmp_path / "schedules.json",
        start_plan,
        busy=lambda: False,
        clock=lambda: datetime(2026, 12, 17, 10, 5),
        hold=lambda: held["why"],
    )
    sched.activate("s")
    assert sched.tick() == [] and started == []
    assert sched.status()["s"]["held_by"] == "system clock not synchronised"
    held["why"] = None
    assert sched.tick() == ["r1"]
    assert sched.status()["s"]["held_by"] is None
