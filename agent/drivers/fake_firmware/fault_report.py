"""Inject every wire fault mid-move into the GRBL and MCU gantries and print what the driver did.

``python -m agent.drivers.fake_firmware.fault_report`` prints, per fault knob: the error raised, how long
after the fault it came, and whether anything still moved afterwards. Runs in a few seconds (emulated
time runs 100x fast); the unit tests in ``tests/drivers`` assert the same things.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from typing import Any

import structlog

from agent.drivers.fake_firmware.base import board, forget_boards
from agent.drivers.grbl import GrblGantry, GrblGantryOptions
from agent.drivers.mcu_gantry import McuGantry, McuGantryOptions

FAST = dict(
    time_scale=0.01, status_poll_s=0.01, reply_timeout_s=0.3, timeout_margin_s=1.0, feed_mm_min=6000.0
)
KNOBS: list[tuple[str, Any]] = [
    ("garble_lines", 1),
    ("drop_bytes", 12),
    ("partial_lines", 1),
    ("silent", True),
    ("error_mid_move", 33),
    ("alarm_mid_move", 1),
    ("disconnect_mid_move", True),
    ("hang_mid_move", True),
]


def _gantry(kind: str) -> tuple[Any, Any]:
    name = uuid.uuid4().hex[:8]
    if kind == "grbl":
        url = f"grblsim://{name}?time_scale=0.01"
        dev = GrblGantry(
            "gantry",
            GrblGantryOptions(
                port=url,
                max_travel_mm=(600.0, 400.0, 150.0),
                status_timeout_s=0.3,
                banner_timeout_s=0.5,
                **FAST,
            ),
        )
    else:
        url = f"mcusim://{name}?board=gantry&time_scale=0.01"
        dev = McuGantry(
            "gantry", McuGantryOptions(port=url, travel_mm=(500.0, 500.0, 200.0), hello_timeout_s=1.0, **FAST)
        )
    dev.open()
    dev.home()
    return dev, board(url)


def inject(kind: str, knob: str, value: Any) -> dict[str, Any]:
    dev, emu = _gantry(kind)
    out: dict[str, Any] = {}

    def move() -> None:
        try:
            dev.move_to(450.0, 300.0, 0.0)
        except Exception as exc:
            out["error"] = exc

    thread = threading.Thread(target=move, daemon=True)
    thread.start()
    end = time.monotonic() + 5.0
    while emu.segment is None and time.monotonic() < end:
        time.sleep(0.001)
    t0 = time.monotonic()
    setattr(emu.faults, knob, value)
    thread.join(10.0)
    elapsed = time.monotonic() - t0
    dev.safe()
    end = time.monotonic() + 3.0
    while emu.segment is not None and time.monotonic() < end:
        time.sleep(0.001)
    result = {
        "driver": kind,
        "knob": knob,
        "error": type(out.get("error")).__name__,
        "detail": str(out.get("error", "no error")),
        "ms": round(elapsed * 1000),
        "moving_after": emu.segment is not None,
    }
    dev.close()
    forget_boards()
    return result


def main() -> int:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))  # table only
    print(f"{'driver':6} {'fault knob':20} {'error':20} {'ms':>6}  moving  message")
    for kind in ("grbl", "mcu"):
        for knob, value in KNOBS:
            r = inject(kind, knob, value)
            print(
                f"{r['driver']:6} {r['knob']:20} {r['error']:20} {r['ms']:6d}  {'YES' if r['moving_after'] else 'no':6}"
                f"  {r['detail'][:80]}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
