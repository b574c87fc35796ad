"""The systemd service protocol: readiness, status text and watchdog pings over ``$NOTIFY_SOCKET``.

systemd's notify protocol (sd_notify(3)) is one datagram per message on an AF_UNIX socket whose path is in
``$NOTIFY_SOCKET`` (a leading ``@`` names the abstract namespace). ``Type=notify`` waits for ``READY=1``;
``WatchdogSec=`` expects ``WATCHDOG=1`` at least every ``$WATCHDOG_USEC`` microseconds and, when they stop,
kills the service (SIGABRT) and restarts it (``Restart=on-failure``). ``$WATCHDOG_PID``, when set, names the
only process the pings are meant for. Outside systemd (no socket) every call is a no-op, so the agent runs the
same under a shell, in a container or in tests.

The pings come from the agent's main loop and only while the agent reports itself healthy, so a main loop
that is stuck, or a status thread that died, stops them and systemd restarts the agent.
"""

from __future__ import annotations

import os
import socket
import time

import structlog

log = structlog.get_logger("phenorig.service")


class Notifier:
    """One connectionless socket to systemd; silent (a no-op) when the agent was not started by it."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = _socket_address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_s = _watchdog_interval(env)
        self._sock: socket.socket | None = None
        self._last_ping = 0.0
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.settimeout(1.0)  # a datagram to a local socket never blocks longer than this

    @property
    def active(self) -> bool:
        return self._sock is not None

    def send(self, *fields: str) -> bool:
        """Send ``KEY=value`` fields in one datagram; False (logged once per failure) if systemd is gone."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), self.address)
            return True
        except OSError as exc:
            log.warning("systemd notify failed", error=str(exc), fields=list(fields))
            return False

    def ready(self, status: str = "running") -> bool:
        return self.send("READY=1", f"STATUS={status}", f"MAINPID={os.getpid()}")

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text[:200]}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def ping(self, healthy: bool, reason: str = "") -> bool:
        """A watchdog ping at half the interval systemd asked for, only while ``healthy``.

        An unhealthy agent says why in its status text and sends no ping: systemd restarts it after
        ``WatchdogSec``, which is the point of the watchdog.
        """
        if self._sock is None or self.watchdog_s is None:
            return False
        if not healthy:
            self.status(f"unhealthy: {reason}")
            return False
        now = time.monotonic()
        if now - self._last_ping < self.watchdog_s / 2:
            return False
        self._last_ping = now
        return self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _socket_address(value: str) -> str | None:
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    log.warning("NOTIFY_SOCKET ignored: not a unix socket path", value=value[:80])
    return None


def _watchdog_interval(env: dict[str, str] | os._Environ[str]) -> float | None:
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if not usec:
        return None
    if pid and pid != str(os.getpid()):
        return None  # meant for another process (e.g. a wrapper shell)
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC ignored: not an integer", value=usec[:80])
        return None
    return value / 1e6 if value > 0 else None
