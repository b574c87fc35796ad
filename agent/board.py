"""Field health of the board: temperature, throttling, card space and write rate, clock sync, USB.

Everything is read from the kernel's own files (sysfs, procfs, ``adjtimex(2)``), so it costs a few
small reads per status period and needs no vendor tool. Each reading is optional: a file that does not exist
on this board (no Pi firmware node on a Jetson, no thermal zone in a container) gives ``None``, never an
error. The roots are parameters so that tests can point them at a fake tree.

Why the clock matters: a Raspberry Pi has no real-time clock, so after a power cut it boots with the time it
last saved until NTP answers. ``adjtimex`` returns ``TIME_ERROR`` while the kernel's clock is not
synchronised; until it is, schedules hold (a slot computed from a wrong clock is a wrong slot) and status
says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("phenorig.board")

# Raspberry Pi firmware throttling flags (the `get_throttled` node; same bits as `vcgencmd get_throttled`).
PI_THROTTLE_BITS = {
    0: "under-voltage",
    1: "arm frequency capped",
    2: "throttled",
    3: "soft temperature limit",
}
PI_THROTTLE_SINCE_BOOT_SHIFT = 16
TIME_ERROR = 5  # adjtimex(2): "clock not synchronized"


def read_text(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None


def cpu_temperatures(sys_root: Path = Path("/sys")) -> dict[str, float]:
    """Every thermal zone in degC, keyed by its type (``cpu-thermal``, ``CPU-therm`` on a Jetson ...)."""
    out: dict[str, float] = {}
    for zone in sorted((sys_root / "class/thermal").glob("thermal_zone*")):
        raw = read_text(zone / "temp")
        if raw is None or not raw.lstrip("-").isdigit():
            continue
        name = read_text(zone / "type") or zone.name
        out[name if name not in out else f"{name}:{zone.name}"] = int(raw) / 1000.0
    return out


def pi_throttling(sys_root: Path = Path("/sys")) -> dict[str, Any] | None:
    raw = read_text(sys_root / "devices/platform/soc/soc:firmware/get_throttled")
    if raw is None:
        return None
    try:
        flags = int(raw, 16)
    except ValueError:
        return None
    now = [name for bit, name in PI_THROTTLE_BITS.items() if flags & (1 << bit)]
    since = [
        name for bit, name in PI_THROTTLE_BITS.items() if flags & (1 << (bit + PI_THROTTLE_SINCE_BOOT_SHIFT))
    ]
    return {"flags": f"0x{flags:x}", "now": now, "since_boot": since}


def cpu_frequency_ratio(sys_root: Path = Path("/sys")) -> float | None:
    """Lowest current/maximum CPU frequency over the cores: well below 1 under load means throttling."""
    ratios = []
    for cpu in (sys_root / "devices/system/cpu").glob("cpu[0-9]*/cpufreq"):
        cur, top = read_text(cpu / "scaling_cur_freq"), read_text(cpu / "cpuinfo_max_freq")
        if cur and top and cur.isdigit() and top.isdigit() and int(top) > 0:
            ratios.append(int(cur) / int(top))
    return round(min(ratios), 3) if ratios else None


class _Timex(ctypes.Structure):
    # struct timex begins with `unsigned int modes`; the kernel writes the rest. The tail is padding large
    # enough for every architecture's layout (about 208 bytes on 64-bit Linux).
    _fields_ = [("modes", ctypes.c_uint), ("_rest", ctypes.c_byte * 508)]


def clock_synchronised() -> bool | None:
    """The kernel's own sync flag (``adjtimex`` read-only call); None where it cannot be asked."""
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        tx = _Timex()
        tx.modes = 0  # read only: needs no privilege
        state = libc.adjtimex(ctypes.byref(tx))
    except (OSError, AttributeError):
        return None
    if state < 0:
        return None
    return state != TIME_ERROR


def usb_devices(sys_root: Path = Path("/sys")) -> dict[str, str]:
    """USB devices by bus path (``1-1.2``) -> ``vendor:product serial`` (what re-enumeration changes)."""
    out = {}
    for dev in (sys_root / "bus/usb/devices").glob("*"):
        if ":" in dev.name:
            continue  # an interface, not a device
        vid, pid = read_text(dev / "idVendor"), read_text(dev / "idProduct")
        if vid is None or pid is None:
            continue
        serial = read_text(dev / "serial") or ""
        out[dev.name] = f"{vid}:{pid} {serial}".strip()
    return out


class BlockWriteRate:
    """Bytes per second written to the block device that holds ``path`` (from its sysfs ``stat``)."""

    SECTOR = 512  # the kernel's stat counts 512-byte sectors whatever the device's block size

    def __init__(self, path: Path, sys_root: Path = Path("/sys")):
        self.stat_file: Path | None = None
        try:
            st = os.stat(path)
            dev = sys_root / f"dev/block/{os.major(st.st_dev)}:{os.minor(st.st_dev)}"
            if (dev / "stat").exists():
                self.stat_file = dev / "stat"
        except OSError:
            pass
        self._last: tuple[float, int] | None = None

    def _sectors_written(self) -> int | None:
        if self.stat_file is None:
            return None
        fields = (read_text(self.stat_file) or "").split()
        return int(fields[6]) if len(fields) > 6 and fields[6].isdigit() else None

    def sample(self) -> float | None:
        sectors = self._sectors_written()
        if sectors is None:
            return None
        now = time.monotonic()
        last, self._last = self._last, (now, sectors)
        if last is None or now <= last[0]:
            return None
        return max(0.0, (sectors - last[1]) * self.SECTOR / (now - last[0]))


def _event(kind: str, **fields: Any) -> dict[str, Any]:
    """A board event on the rig's event key: ``{"type": "board", "kind": ..., "time_ns": ...}``."""
    return {"type": "board", "kind": kind, "time_ns": time.time_ns(), **fields}


class BoardMonitor:
    """Sampled by the agent's status loop: a status dict, and events for what changed since last time."""

    def __init__(
        self,
        storage_dir: Path,
        sys_root: Path = Path("/sys"),
        clock_source: Any = clock_synchronised,
        hot_c: float = 80.0,
        low_free_mb: float = 500.0,
    ):
        self.storage_dir = Path(storage_dir)
        self.sys_root = sys_root
        self.clock_source = clock_source
        self.hot_c = hot_c
        self.low_free_mb = low_free_mb
        self.write_rate = BlockWriteRate(self.storage_dir, sys_root)
        self._usb = usb_devices(sys_root)
        self._clock_ok: bool | None = clock_source()
        self._last: dict[str, Any] = {}

    def clock_hold(self) -> str | None:
        """Why schedules must wait (the clock is not synchronised), or None."""
        if self._clock_ok is False:
            return "system clock not synchronised (no RTC and no NTP answer yet)"
        return None

    def _free_mb(self) -> float | None:
        try:
            st = os.statvfs(self.storage_dir)
        except OSError:
            return None
        return round(st.f_bavail * st.f_frsize / 1e6, 1)

    def sample(self) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        events: list[dict[str, Any]] = []
        clock_ok = self.clock_source()
        if clock_ok != self._clock_ok:
            events.append(_event("clock", synchronised=clock_ok))
            self._clock_ok = clock_ok
        usb = usb_devices(self.sys_root)
        for bus_path in sorted(set(usb) | set(self._usb)):
            before, after = self._usb.get(bus_path), usb.get(bus_path)
            if before != after:
                kind = "usb_added" if before is None else "usb_removed" if after is None else "usb_changed"
                events.append(_event(kind, bus_path=bus_path, device=after or before))
        self._usb = usb
        temps = cpu_temperatures(self.sys_root)
        rate = self.write_rate.sample()
        status = {
            "cpu_temp_c": max(temps.values()) if temps else None,
            "thermal_zones": temps,
            "throttling": pi_throttling(self.sys_root),
            "cpu_freq_ratio": cpu_frequency_ratio(self.sys_root),
            "storage_free_mb": self._free_mb(),
            "storage_write_mb_s": None if rate is None else round(rate / 1e6, 2),
            "clock_synchronised": clock_ok,
            "usb_devices": len(usb),
        }
        status["warnings"] = self._warnings(status)
        self._last = status
        return status, events

    def _warnings(self, s: dict[str, Any]) -> list[str]:
        out = []
        if s["cpu_temp_c"] is not None and s["cpu_temp_c"] >= self.hot_c:
            out.append(f"CPU at {s['cpu_temp_c']:.0f} degC")
        if s["throttling"] and s["throttling"]["now"]:
            out.append("throttling: " + ", ".join(s["throttling"]["now"]))
        if s["storage_free_mb"] is not None and s["storage_free_mb"] < self.low_free_mb:
            out.append(f"storage: {s['storage_free_mb']:.0f} MB free")
        if s["clock_synchronised"] is False:
            out.append("clock not synchronised")
        return out

    @property
    def last(self) -> dict[str, Any]:
        return self._last
