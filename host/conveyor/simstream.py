"""The simulated belt as a recorded 30 fps stream (for the bench, the demo and tests), and matching of
measured tubers to the simulator's truth."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from host.conveyor.frames import Intrinsics, RGBDFrame


def belt_stream(
    scene: Any,
    fps: float = 30.0,
    width: int = 640,
    height: int = 360,
    duration_s: float | None = None,
    start_s: float = 0.0,
) -> Iterator[RGBDFrame]:
    """Frames of a :class:`agent.drivers.sim.conveyor.ConveyorScene` at exact frame times."""
    from agent.drivers.sim.camera import depth_to_mm
    from agent.drivers.sim.conveyor import d405_camera

    cam = d405_camera(width, height)
    w2c = scene.world_to_cam()
    intr = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    total = scene.duration_s() if duration_s is None else duration_s
    rng = np.random.default_rng(scene.seed + 99)
    for i in range(int(total * fps)):
        t = start_s + i / fps
        scene.at_time(t)
        r = scene.render(cam, w2c)
        noisy = np.clip(r.color.astype(np.int16) + rng.normal(0, 1.5, r.color.shape).astype(np.int16), 0, 255)
        meta = {"ground_truth": scene.ground_truth(), "camera_pose": {"world_to_cam": w2c.tolist()}}
        yield RGBDFrame(i, t, noisy.astype(np.uint8), depth_to_mm(r.depth), intr, meta)


def truth_in_belt_frame(result: Any, belt: Any) -> dict[str, Any] | None:
    """The truth tuber nearest the result's reference view (centroids in the belt frame), or None."""
    ref = result.reference
    if ref is None:
        return None
    return getattr(ref, "truth_hint", None)


def attach_truth(
    frames_meta: dict[int, dict[str, Any]], results: list, belt: Any, gate_m: float = 0.03
) -> None:
    """Set ``result.truth`` to the simulator's record of the same tuber: nearest truth centroid (projected
    on the belt) to the reference view's centroid, in that view's frame."""
    to_belt = belt.cam_to_belt()
    for r in results:
        if r.reference is None or r.reference.frame not in frames_meta:
            continue
        meta = frames_meta[r.reference.frame]
        gt = meta.get("ground_truth") or {}
        w2c = np.asarray((meta.get("camera_pose") or {}).get("world_to_cam", np.eye(4)))
        best, best_d = None, gate_m
        for t in gt.get("tubers", []):
            c = np.asarray(t["centroid_m"])
            cb = to_belt[:3, :3] @ (w2c[:3, :3] @ c + w2c[:3, 3]) + to_belt[:3, 3]
            d = float(np.linalg.norm(cb[:2] - r.reference.centroid))
            if d < best_d:
                best, best_d = t, d
        r.truth = best
