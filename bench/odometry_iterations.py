"""RGB-D odometry iterations per pyramid level, by measurement: frame pairs of the simulated greenhouse
loop registered from a start like the tracker's (the true motion with its translation 10 % short, as a
constant-velocity guess is), for several iteration schedules (coarse to fine); heading and translation
error against the truth and CPU time per registration, with ratios to the (10, 5, 3) baseline.

    PYTHONPATH=. python bench/odometry_iterations.py                  # seed 12, 640x480, 15 fps, 8 pairs
    PYTHONPATH=. python bench/odometry_iterations.py --seed 21 --width 320 --height 240 --fps 10

Why it matters: with too few iterations at the finest level a sideways step along the row stops short and
the rest looks like a turn; the tracker's next frame starts from that result, so the error compounds with
the frame rate (issue 18: 640x480 at 15 fps scored 0.08-0.10 m RMSE where 320x240 at 10 fps scored 0.05).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

SCHEDULES = [(10, 5, 3), (3, 5, 10), (3, 10), (10,), (2, 5, 20)]


def _pairs(seed: int, width: int, height: int, fps: float, count: int):
    """(source frame, target frame, true source->target) pairs spread over the loop, 4 frames apart."""
    from agent.drivers.sim.greenhouse import GreenhouseScene, d435i_camera
    from host.mapping.frames import greenhouse_frame

    scene = GreenhouseScene(seed)
    cam = d435i_camera(width, height)
    rng = np.random.default_rng(seed + 99)
    start = scene.motion.standstill_s + 2.0
    out = []
    for k, t in enumerate(np.linspace(start, scene.duration_s() - 2.0, count)):
        t = round(t * fps) / fps
        a = greenhouse_frame(scene, 2 * k, t, cam, rng, t - 1 / fps)
        b = greenhouse_frame(scene, 2 * k + 1, t + 4 / fps, cam, rng, t + 3 / fps)
        ta, tb = (np.asarray(f.meta["ground_truth"]["cam_to_world"]) for f in (a, b))
        out.append((b, a, np.linalg.inv(ta) @ tb))
    return out


def _heading_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))


def measure(pairs, schedules) -> dict[tuple, np.ndarray]:
    """Per schedule: (pairs, 3) rotation error deg, translation error mm, CPU ms."""
    import open3d as o3d

    from host.mapping.odometry import Tracker

    tracker = Tracker(pairs[0][0])
    odo = o3d.t.pipelines.odometry
    rows: dict[tuple, list] = {s: [] for s in schedules}
    for src_frame, dst_frame, true in pairs:
        src = tracker.rgbd(src_frame.color, src_frame.depth_mm)
        dst = tracker.rgbd(dst_frame.color, dst_frame.depth_mm)
        init = true.copy()
        init[:3, 3] *= 0.9
        for s in schedules:
            crit = [odo.OdometryConvergenceCriteria(n) for n in s]
            c0 = time.process_time()
            res = odo.rgbd_odometry_multi_scale(
                src, dst, tracker.K_t, o3d.core.Tensor(init), 1000.0, tracker.options.depth_max_m, crit
            )
            cpu = time.process_time() - c0
            err = np.linalg.inv(true) @ res.transformation.numpy()
            rows[s].append((_heading_deg(err[:3, :3]), 1000 * np.linalg.norm(err[:3, 3]), 1000 * cpu))
    return {s: np.array(v) for s, v in rows.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--pairs", type=int, default=8)
    args = ap.parse_args(argv)
    pairs = _pairs(args.seed, args.width, args.height, args.fps, args.pairs)
    rows = measure(pairs, SCHEDULES)
    base = rows[SCHEDULES[0]]
    print(f"\nodometry iterations: seed {args.seed}, {args.width}x{args.height}, {len(pairs)} pairs 4 frames "
          f"apart at {args.fps:g} fps\n")  # fmt: skip
    print(f"{'schedule':<14} {'rot err deg (mean / max)':>25} {'trans err mm (mean / max)':>26} {'CPU ms':>8} "
          f"{'x base':>7}")  # fmt: skip
    for s, v in rows.items():
        print(f"{str(s):<14} {v[:, 0].mean():>12.3f} / {v[:, 0].max():<10.3f} {v[:, 1].mean():>12.1f} / "
              f"{v[:, 1].max():<11.1f} {v[:, 2].mean():>8.1f} {v[:, 2].mean() / base[:, 2].mean():>7.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
