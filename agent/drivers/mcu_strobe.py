"""Strobe / trigger controller on a PhenoRig MCU board (``mcu.strobe``).

``fire`` arms the strobe channels and camera trigger outputs with delay and pulse width, then fires them
together; the reply carries the controller's microsecond timestamp of each pulse. A duty-cycle guard
(LED drivers such as the field stereo rig's are rated at 10 %) refuses unsafe settings before anything is
sent, and the board has its own guard too. Strobes are forced off on any fault and on shutdown.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

from pydantic import Field

from agent.drivers.base import Role, Trigger
from agent.drivers.mcu_protocol import McuDevice, McuDeviceOptions, McuError, reply_number
from agent.drivers.serial_link import ReconnectPolicy
from agent.errors import DeviceError, DeviceRejected, LimitError, ProtocolError


class McuStrobeOptions(McuDeviceOptions):
    reconnect: ReconnectPolicy = ReconnectPolicy.IDLE  # stateless outputs: safe to reopen between steps
    channels: list[int] = Field(default_factory=lambda: [1], min_length=1, description="strobe outputs")
    trigger_outputs: list[int] = Field(default_factory=list, description="camera trigger outputs")
    trigger_pulse_us: float = Field(default=100.0, gt=0, le=100_000)
    max_duty: float = Field(default=0.10, gt=0, le=1.0, description="LED driver duty-cycle rating")
    max_pulse_us: float = Field(default=10_000.0, gt=0, le=1_000_000)
    duty_window_s: float = Field(default=1.0, gt=0, le=60)


def duty_guard(
    device: str,
    history: deque[tuple[float, float]],
    pulse_us: float,
    max_pulse_us: float,
    max_duty: float,
    window_s: float,
    now: float | None = None,
) -> None:
    """Refuse a pulse that is too long or would push the on-time over ``max_duty`` within the window."""
    if not 0 < pulse_us <= max_pulse_us:
        raise LimitError(device, f"pulse {pulse_us:g} us outside (0, {max_pulse_us:g}] us")
    now = time.monotonic() if now is None else now
    on_us = sum(w for t, w in history if now - t < window_s) + pulse_us
    duty = on_us / (window_s * 1e6)
    if duty > max_duty:
        raise LimitError(
            device,
            f"a {pulse_us:g} us pulse would make the duty cycle {duty:.1%} over "
            f"{window_s:g} s, above the LED driver's {max_duty:.0%} rating; refused",
        )


class McuStrobe(McuDevice):
    role = Role.STROBE
    Options = McuStrobeOptions
    board_kind = "strobe"
    kind = "mcu.strobe"

    def __init__(self, name: str, options: McuStrobeOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.history: deque[tuple[float, float]] = deque(maxlen=10_000)
        self.pulses = 0
        self.lit = False

    def after_open(self) -> None:
        cfg = self.request("CONFIG")
        missing = [c for c in self.options.channels if c > int(cfg["channels"])]
        missing += [f"trig{c}" for c in self.options.trigger_outputs if c > int(cfg["triggers"])]
        if missing:
            raise DeviceRejected(self.name, f"the controller has no output(s) {missing}")
        self.off()

    def fire(
        self, trigger: Trigger, pulse_us: float, delay_us: float = 0.0, timeout: float | None = None
    ) -> dict[str, Any]:
        with self._op_lock:
            self.ready()
            duty_guard(
                self.name,
                self.history,
                pulse_us,
                self.options.max_pulse_us,
                self.options.max_duty,
                self.options.duty_window_s,
            )
            try:
                self.request(
                    "ARM",
                    timeout,
                    ch=self.options.channels,
                    pulse_us=pulse_us,
                    delay_us=delay_us,
                    trig=self.options.trigger_outputs or [0],
                    trig_us=self.options.trigger_pulse_us,
                )
                r = self.request("FIRE", timeout)
            except McuError as exc:
                self.off()
                if exc.code == 8:
                    raise LimitError(
                        self.name, f"controller refused: duty-cycle limit ({exc.detail})"
                    ) from exc
                raise
            except DeviceError:
                self.off()  # on any fault the LEDs go dark
                raise
            self.history.append((time.monotonic(), pulse_us))
            self.pulses += 1
            try:
                strobes = [_pulse(p) for p in r["strobe"].split("/") if p != "0"]
                trigs = [_pulse(p) for p in r["trig"].split("/") if p != "0"]
                t_us = int(r["t_us"])
            except (KeyError, ValueError) as exc:
                self.off()
                raise ProtocolError(self.name, f"FIRE reply {r} is malformed: {exc}") from None
            return {
                "trigger_id": trigger.trigger_id,
                "controller_t_us": t_us,
                "pulse_us": pulse_us,
                "delay_us": delay_us,
                "strobes": strobes,
                "triggers": trigs,
            }

    def off(self) -> None:
        """All outputs off; raises if the board cannot be told (``safe()`` swallows that)."""
        self.request("OFF", min(0.5, self.options.reply_timeout_s))
        self.lit = False

    def _safe(self) -> None:
        if self.link.is_open:
            self.off()

    def close(self) -> None:
        self.safe()
        super().close()

    def probe_state(self) -> dict[str, Any]:
        st = self.request("STATUS")
        return {
            "state": st.get("state"),
            "lit": st.get("lit"),
            "duty": reply_number(self.name, st, "duty", float, 0.0),
        }

    def health(self) -> dict[str, Any]:
        return {**super().health(), "pulses": self.pulses}


def _pulse(text: str) -> dict[str, Any]:
    ch, start, width = text.split(":")
    return {"output": int(ch), "start_us": int(start), "width_us": float(width)}
