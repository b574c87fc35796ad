"""RGB-D(+IMU) frames for mapping: from a recorded UGV run, a plain folder, or the simulated greenhouse.

Frames are :class:`host.conveyor.frames.RGBDFrame` (colour RGB uint8, depth uint16 mm aligned to colour,
intrinsics, time). For mapping, ``meta["imu"]`` holds the IMU samples since the previous frame as dicts
``t_s`` (seconds on the frame clock), ``accel_mps2`` and ``gyro_rps`` (camera axes), and a simulated frame's
``meta["ground_truth"]`` carries its true ``cam_to_world``.

A plain folder is the conveyor's layout (``color/*.png``, 16-bit ``depth/*.png``, ``intrinsic(s).json``)
plus, optionally, ``timestamps.txt`` (one time in seconds per frame, in name order; TUM-style lines
``t name`` are accepted too) and ``imu.csv`` (``t_s,ax,ay,az,gx,gy,gz``, camera axes, header line allowed).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from agent.errors import ReconstructionError, StorageError
from host.conveyor.frames import Intrinsics, RGBDFrame, folder_frames, run_frames


def _finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise StorageError(f"{what}: not a finite number")
    return value


def read_timestamps(path: Path, count: int) -> list[float]:
    """One time per frame (s), strictly increasing."""
    times = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            times.append(_finite(float(line.split()[0].rstrip(",")), f"{path}:{n}"))
        except ValueError:
            raise StorageError(f"{path}:{n}: not a time in seconds: {line[:40]!r}") from None
    if len(times) != count:
        raise StorageError(f"{path}: {len(times)} timestamps for {count} frames")
    if any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise StorageError(f"{path}: timestamps must increase strictly")
    return times


def read_imu_csv(path: Path) -> np.ndarray:
    """(N, 7) t, accel xyz, gyro xyz; a header line is skipped."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = [p.strip() for p in line.replace(";", ",").split(",") if p.strip()]
        if not parts or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(p) for p in parts]
        except ValueError:
            if n == 1:
                continue  # header
            raise StorageError(f"{path}:{n}: not 7 numbers: {line[:60]!r}") from None
        if len(values) != 7 or not all(math.isfinite(v) for v in values):
            raise StorageError(f"{path}:{n}: need 7 finite numbers (t_s, ax, ay, az, gx, gy, gz)")
        rows.append(values)
    data = np.asarray(rows, float).reshape(-1, 7)
    if len(data) and np.any(np.diff(data[:, 0]) <= 0):
        raise StorageError(f"{path}: IMU times must increase strictly")
    return data


def _imu_dicts(rows: np.ndarray) -> list[dict[str, Any]]:
    return [{"t_s": float(r[0]), "accel_mps2": r[1:4].tolist(), "gyro_rps": r[4:7].tolist()} for r in rows]


def mapping_folder_frames(folder: Path, fps: float = 15.0, intrinsics_file: Path | None = None):
    """(frames iterator, count) of a plain folder (see the module docstring)."""
    folder = Path(folder)
    count = len(list((folder / "depth").glob("*.png"))) if (folder / "depth").is_dir() else 0
    stamps = folder / "timestamps.txt"
    times = read_timestamps(stamps, count) if stamps.exists() else None
    imu = read_imu_csv(folder / "imu.csv") if (folder / "imu.csv").exists() else None

    def frames() -> Iterator[RGBDFrame]:
        previous = -math.inf
        for frame in folder_frames(folder, fps, intrinsics_file):
            if times is not None:
                frame.t_s = times[frame.index] - times[0]
            if imu is not None:
                t0 = times[0] if times is not None else 0.0
                rel = imu[:, 0] - t0
                pick = (rel > previous) & (rel <= frame.t_s)
                frame.meta["imu"] = _imu_dicts(np.column_stack([rel[pick], imu[pick, 1:]]))
            previous = frame.t_s
            yield frame

    return frames(), count


def mapping_run_frames(run_dir: Path):
    """(frames iterator, count, manifest) of a recorded run; IMU times become seconds on the frame clock."""
    frames, count, manifest = run_frames(run_dir)

    def with_imu() -> Iterator[RGBDFrame]:
        t0_ns = None
        for frame in frames:
            if t0_ns is None:
                t0_ns = int(frame.meta.get("capture_ns") or 0)
            samples = []
            for s in frame.meta.get("imu") or []:
                try:
                    samples.append(
                        {
                            "t_s": (int(s["t_ns"]) - t0_ns) / 1e9,
                            "accel_mps2": s["accel_mps2"],
                            "gyro_rps": s["gyro_rps"],
                        }
                    )
                except (KeyError, TypeError, ValueError):
                    raise ReconstructionError(
                        f"{run_dir}: frame {frame.index} has a malformed IMU sample"
                    ) from None
            frame.meta = {**frame.meta, "imu": samples}
            yield frame

    return with_imu(), count, manifest


def greenhouse_frame(scene: Any, index: int, t: float, cam: Any, rng: np.random.Generator, t_prev: float):
    """One frame of the simulated greenhouse at time ``t``: colour with sensor noise, D435i-like depth,
    the IMU samples since ``t_prev`` and the frame's ground truth."""
    from agent.drivers.sim.camera import depth_to_mm

    intr = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    scene.at_time(t)
    r = scene.render(cam, scene.world_to_cam())
    noise = rng.normal(0, 1.5, r.color.shape).astype(np.int16)
    color = np.clip(r.color.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    meta = {"ground_truth": scene.ground_truth(), "imu": scene.imu_between(t_prev, t)}
    return RGBDFrame(index, t, color, depth_to_mm(r.depth, 0.1, 10.0), intr, meta)


def greenhouse_stream(
    scene: Any, fps: float = 15.0, width: int = 640, height: int = 480, duration_s: float | None = None
) -> Iterator[RGBDFrame]:
    """Frames of :class:`agent.drivers.sim.greenhouse.GreenhouseScene` at exact frame times (see
    :func:`greenhouse_frame`)."""
    from agent.drivers.sim.greenhouse import d435i_camera

    cam = d435i_camera(width, height)
    total = scene.duration_s() if duration_s is None else min(duration_s, scene.duration_s())
    rng = np.random.default_rng(scene.seed + 99)
    previous = -1.0 / fps
    for i in range(int(total * fps)):
        t = i / fps
        yield greenhouse_frame(scene, i, t, cam, rng, previous)
        previous = t


def greenhouse_true_keyframes(
    scene: Any, width: int, height: int, spacing_m: float = 0.10, fps: float = 10.0
):
    """Keyframes of the simulated greenhouse at the TRUE poses, one every ``spacing_m`` of the path (the
    tracker's spacing), with each one's object ids: for studies and tests of the fruit measurements
    without the tracking's error. (keyframes, object-id images, K)."""
    from agent.drivers.sim.greenhouse import d435i_camera
    from host.mapping.odometry import Keyframe

    cam = d435i_camera(width, height)
    rng = np.random.default_rng(scene.seed + 99)
    out, ids, last, path = [], [], None, 0.0
    for i in range(int(scene.duration_s() * fps)):
        pose = np.linalg.inv(scene.world_to_cam(i / fps))
        step = 0.0 if last is None else float(np.linalg.norm(pose[:3, 3] - last[:3, 3]))
        if last is not None and step < spacing_m:
            continue
        last, path = pose, path + step
        frame = greenhouse_frame(scene, i, i / fps, cam, rng, i / fps)
        out.append(Keyframe(i, frame.t_s, pose, frame.color, frame.depth_mm, path))
        ids.append(scene.last_object_id)
    return out, ids, cam.K
