"""How busy the machine was while a bench ran, from the kernel's own counters.

A wall-clock rate means something only on an idle machine: a neighbour that takes a core for half
the run takes a share of every figure. The load average says how many threads wanted a core (the
bench's own included); ``/proc/stat`` minus this process's own CPU says how much the other
processes actually took, which is what disturbs the bench.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

IDLE_OTHERS_CORES = 0.25  # other processes' average use of the machine that still counts as idle
IDLE_START_LOAD = 2.0  # a 1-minute load average above this at the start: busy before we began


def _busy_cpu_s() -> float | None:
    """CPU seconds the whole machine has spent busy since boot (None where there is no /proc)."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            fields = [int(x) for x in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


@dataclass
class LoadReport:
    load_start: float
    load_end: float
    others_cores: float | None  # other processes' average CPU use during the span, in cores
    cores: int

    @property
    def idle(self) -> bool:
        others_ok = self.others_cores is None or self.others_cores <= IDLE_OTHERS_CORES
        return others_ok and self.load_start <= IDLE_START_LOAD

    def describe(self) -> str:
        others = "unknown" if self.others_cores is None else f"{self.others_cores:.2f}"
        return (
            f"load average {self.load_start:.1f} at start, {self.load_end:.1f} at end (this bench"
            f" included); other processes used {others} of {self.cores} cores on average"
        )

    def busy_reason(self) -> str:
        return f"load {self.load_start:.1f} at start, other processes used {self.others_cores or 0:.2f} cores"


class MachineLoad:
    """``with MachineLoad() as load: ...`` then ``load.report``."""

    def __enter__(self) -> MachineLoad:
        self._load0 = os.getloadavg()[0]
        self._t0, self._busy0, self._own0 = time.monotonic(), _busy_cpu_s(), _own_cpu_s()
        return self

    def __exit__(self, *exc) -> None:
        wall = max(time.monotonic() - self._t0, 1e-9)
        busy = _busy_cpu_s()
        others = None
        if busy is not None and self._busy0 is not None:
            others = max(0.0, (busy - self._busy0) - (_own_cpu_s() - self._own0)) / wall
        self.report = LoadReport(self._load0, os.getloadavg()[0], others, os.cpu_count() or 1)
