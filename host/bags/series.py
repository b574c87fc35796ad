"""Joint states and odometry as rig poses at a frame's time; IMU/odometry/joint messages as series lines."""

from __future__ import annotations

import bisect
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, TextIO

from scipy.spatial.transform import Rotation

from agent.fsutil import fsync_dir
from host.bags.mapping import PoseSources


def _stamp(msg: Any, fallback_ns: int) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) or fallback_ns


def _finite(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)


class PoseTrack:
    """Samples of named pose values (``turntable_deg``, ``x_mm``...) over time, read back at a time by
    linear interpolation between neighbours, or the nearest end within a tolerance."""

    def __init__(self) -> None:
        self.samples: dict[str, tuple[list[int], list[float]]] = {}

    def _put(self, name: str, t_ns: int, value: float) -> None:
        if not math.isfinite(value):
            return
        times, values = self.samples.setdefault(name, ([], []))
        i = bisect.bisect(times, t_ns)
        times.insert(i, t_ns)
        values.insert(i, value)

    def add_joints(self, msg: Any, log_ns: int, sources: PoseSources) -> None:
        t_ns = _stamp(msg, log_ns)
        positions = dict(zip(msg.name, (float(p) for p in msg.position), strict=False))
        if sources.turntable_joint and sources.turntable_joint in positions:
            self._put("turntable_deg", t_ns, math.degrees(positions[sources.turntable_joint]))
        for joint, key in zip(sources.gantry_joints, ("x_mm", "y_mm", "z_mm"), strict=True):
            if joint in positions:
                self._put(key, t_ns, positions[joint] * 1000.0)

    def add_odometry(self, msg: Any) -> None:
        t_ns = _stamp(msg, 0)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        for key, value in (("x_mm", p.x * 1000.0), ("y_mm", p.y * 1000.0), ("z_mm", p.z * 1000.0)):
            self._put(key, t_ns, value)
        if _finite([q.x, q.y, q.z, q.w]) and (q.x or q.y or q.z or q.w):
            yaw = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("zyx", degrees=True)[0]
            self._put("yaw_deg", t_ns, float(yaw))

    def at(self, t_ns: int, tolerance_ns: int) -> dict[str, float]:
        out = {}
        for name, (times, values) in self.samples.items():
            i = bisect.bisect_left(times, t_ns)
            if i < len(times) and times[i] == t_ns:
                out[name] = values[i]
            elif 0 < i < len(times):
                w = (t_ns - times[i - 1]) / (times[i] - times[i - 1])
                out[name] = values[i - 1] + w * (values[i] - values[i - 1])
            elif i == 0 and times[0] - t_ns <= tolerance_ns:
                out[name] = values[0]
            elif i == len(times) and t_ns - times[-1] <= tolerance_ns:
                out[name] = values[-1]
        return {k: round(v, 6) for k, v in out.items()}


def _vec(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def series_line(msg: Any, msgtype: str, log_ns: int) -> dict[str, Any] | None:
    """One JSON line of a series message (non-finite values become None); None for other types."""
    line: dict[str, Any] = {"t_ns": _stamp(msg, log_ns), "log_ns": log_ns}
    if msgtype == "sensor_msgs/msg/Imu":
        q = msg.orientation
        line |= {
            "angular_velocity_rad_s": _vec(msg.angular_velocity),
            "linear_acceleration_m_s2": _vec(msg.linear_acceleration),
            "orientation_xyzw": [float(q.x), float(q.y), float(q.z), float(q.w)],
        }
    elif msgtype == "nav_msgs/msg/Odometry":
        q = msg.pose.pose.orientation
        line |= {
            "frame_id": str(msg.header.frame_id),
            "child_frame_id": str(msg.child_frame_id),
            "position_m": _vec(msg.pose.pose.position),
            "orientation_xyzw": [float(q.x), float(q.y), float(q.z), float(q.w)],
            "linear_velocity_m_s": _vec(msg.twist.twist.linear),
            "angular_velocity_rad_s": _vec(msg.twist.twist.angular),
        }
    elif msgtype == "sensor_msgs/msg/JointState":
        line |= {
            "name": [str(n) for n in msg.name],
            "position": [float(p) for p in msg.position],
            "velocity": [float(v) for v in msg.velocity],
            "effort": [float(e) for e in msg.effort],
        }
    else:
        return None
    return _no_nan(line)


def _no_nan(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    return value


class SeriesFiles:
    """Series lines go to disk as they are read (hours of 200 Hz IMU must not sit in memory): into a
    temporary folder beside the runs, moved into the run's ``series/`` when the import succeeds."""

    def __init__(self, out: Path):
        self.out = out
        self.folder: Path | None = None  # made at the first line: a refused import leaves nothing
        self._files: dict[str, TextIO] = {}
        self.counts: dict[str, int] = {}

    def write(self, name: str, line: dict[str, Any]) -> None:
        handle = self._files.get(name)
        if handle is None:
            if self.folder is None:
                self.out.mkdir(parents=True, exist_ok=True)
                self.folder = Path(tempfile.mkdtemp(prefix=".import-series-", dir=self.out))
            handle = self._files[name] = open(self.folder / f"{name}.jsonl", "w", encoding="utf-8")  # noqa: SIM115
        handle.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
        self.counts[name] = self.counts.get(name, 0) + 1

    def close(self) -> None:
        for handle in self._files.values():
            handle.flush()
            os.fsync(handle.fileno())
            handle.close()
        self._files.clear()

    def move_into(self, run_dir: Path) -> None:
        self.close()
        if self.counts:
            target = run_dir / "series"
            target.mkdir(exist_ok=True)
            for name in self.counts:
                os.replace(self.folder / f"{name}.jsonl", target / f"{name}.jsonl")
            fsync_dir(target)  # the renames must survive a power cut too
        self.discard()

    def discard(self) -> None:
        self.close()
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
