"""CPU seconds of each thread of this process, grouped by what the thread does (Linux ``/proc``).

Python threads are named by their ``threading`` name (the bench and the product name theirs:
``MainThread`` is the agent's caller, ``frame-send`` the sender, ``frame-check_N`` the host's check
workers, ``host-lane`` the bench's host loop); Zenoh's runtime threads by their kernel name
(``tx-N``, ``rx-N``, ``net-N`` ...). A thread that ended between two snapshots is not counted, so
snapshot while the threads of interest are alive.
"""

from __future__ import annotations

import os
import threading
from collections import defaultdict

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _group(comm: str, python_name: str | None) -> str:
    if python_name is not None:
        return python_name.rstrip("0123456789").rstrip("_-") or python_name
    return f"zenoh {comm.rstrip('0123456789').rstrip('-')}"


def snapshot() -> dict[int, tuple[str, float]]:
    """native thread id -> (group, CPU seconds so far); empty where there is no /proc."""
    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    out = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii", errors="replace") as fh:
                stat = fh.read()
        except OSError:
            continue  # ended meanwhile
        comm = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        cpu = (int(fields[11]) + int(fields[12])) * _TICK_S  # utime + stime
        out[int(tid)] = (_group(comm, names.get(int(tid))), cpu)
    return out


def spent(before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]]) -> dict[str, float]:
    """CPU seconds each group spent between two snapshots (threads new since ``before`` count from 0)."""
    groups: dict[str, float] = defaultdict(float)
    for tid, (group, cpu) in after.items():
        groups[group] += cpu - before.get(tid, (group, 0.0))[1]
    return dict(groups)
