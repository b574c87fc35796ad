"""Alarm -> recovered time of the GRBL driver on the emulator's 1.1h timing, for ALARM:1, 2, 3 and 9.

``python bench/alarm_recovery.py [--repeats N]`` raises each alarm the way it happens on a rig, then
times ``recover()`` (reset on GRBL's timing, resynchronise, re-home) from the moment the ``ALARM`` line
arrived until the gantry is homed and Idle again. Baseline, measured in the same run: ``recover()`` on
the same gantry with no alarm (a reset and resynchronisation only), so the ratio shows what the alarm
(GRBL's 500 ms report delay, the reset it discards, the re-homing) costs. "engine resets lost" counts
resets GRBL discarded inside its 500 ms window (the engine's ``safe()`` runs first, as on a fault; it
sends no reset into an alarm any more, so this stays 0). Motion runs 100x fast (time_scale 0.01); GRBL's 500 ms alarm report delay and the serial
exchanges run in real time, as on the board.

    ALARM:1  hard limit: a move onto the X homing switch (a config without the pull-off margin)
    ALARM:2  soft limit: a target beyond GRBL's own $130 travel (a config whose limits are too wide)
    ALARM:3  reset while moving (the engine's abort of a move)
    ALARM:9  homing fail: the switch not found during $H
"""

from __future__ import annotations

import argparse
import logging
import statistics
import threading
import time
import uuid

import structlog

from agent.drivers.fake_firmware import board, forget_boards
from agent.drivers.grbl import GrblGantry, GrblGantryOptions
from agent.errors import DeviceError

TRAVEL = (600.0, 400.0, 150.0)


def gantry(**over: object) -> tuple[GrblGantry, object]:
    url = f"grblsim://bench{uuid.uuid4().hex[:8]}?time_scale=0.01"
    opts = dict(
        port=url,
        max_travel_mm=TRAVEL,
        time_scale=0.01,
        status_poll_s=0.01,
        status_timeout_s=0.5,
        reply_timeout_s=1.0,
        banner_timeout_s=1.0,
        feed_mm_min=6000.0,
    )
    opts.update(over)
    g = GrblGantry("gantry", GrblGantryOptions(**opts))
    g.open()
    g.home()
    return g, board(url)


def provoke(code: int, g: GrblGantry, emu: object) -> None:
    try:
        if code == 1:
            g.move_to(600.0, 200.0, 75.0)
        elif code == 2:
            g.move_to(650.0, 200.0, 75.0)
        elif code == 3:
            t = threading.Timer(0.05, g.soft_reset)
            t.start()
            g.move_to(10.0, 10.0, 10.0)
        elif code == 9:
            g.move_to(100.0, 100.0, 50.0)
            emu.faults.alarm_mid_move = 9
            g.home()
    except DeviceError:
        pass
    end = time.monotonic() + 3.0
    while g.alarm != code and time.monotonic() < end:
        time.sleep(0.001)
    if g.alarm != code:
        raise RuntimeError(f"ALARM:{code} was not raised (driver saw {g.alarm})")


def measure(code: int) -> dict[str, float]:
    wide = {"soft_limits_mm": ((0.0, 700.0), (0.0, 400.0), (0.0, 150.0))} if code in (1, 2) else {}
    g, emu = gantry(**wide)
    try:
        provoke(code, g, emu)
        g.safe()  # what the engine does on a fault: its reset lands inside GRBL's 500 ms window
        start = g.alarm_at
        g.recover()
        recovered = time.monotonic() - start
        ok = g.homed and emu.state == "Idle" and g.health()["ok"]
        homing = emu.homing_s * 0.01  # the re-homing inside the recovery (emulated seconds, scaled)
        t0 = time.monotonic()
        g.recover()  # baseline: the same call with no alarm (reset, resynchronise; Idle, so no homing)
        baseline = time.monotonic() - t0
        return {
            "recovered_s": recovered,
            "homing_s": homing,
            "baseline_s": baseline,
            "ok": ok,
            "lost_resets": emu.lost_resets,
        }
    finally:
        g.close()
        forget_boards()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    print(
        f"{'alarm':8} {'alarm->recovered s':>19} {'of which homing s':>18} {'no-alarm reset+sync s':>22}"
        f" {'ratio':>6}  ok  engine resets lost"
    )
    for code in (1, 2, 3, 9):
        runs = [measure(code) for _ in range(args.repeats)]
        rec = statistics.median(r["recovered_s"] for r in runs)
        homing = statistics.median(r["homing_s"] for r in runs)
        base = statistics.median(r["baseline_s"] for r in runs)
        ok = all(r["ok"] for r in runs)
        lost = sum(r["lost_resets"] for r in runs)
        print(
            f"ALARM:{code:<2} {rec:19.3f} {homing:18.3f} {base:22.3f} {rec / base:6.2f}  {'yes' if ok else 'NO':3}"
            f" {lost:3d}/{len(runs)}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
