"""Does ``trajectory_passes`` catch a drifting trajectory, and pass a good one? One simulated row mapped,
then its optimised keyframes re-integrated with a heading-rate error (a gyro offset the tracker did not
learn, loop closure not applied to it): the true RMSE against the simulator's poses (evo, as the bench) and
the check's figure and verdict, per rate, with the undrifted run as the baseline of the same run.

    nice -n 5 env PYTHONPATH=. python bench/trajectory_drift.py --seed 21 --rates 0.01 0.02 0.03 0.04 -0.03
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--rates", type=float, nargs="+", default=[0.01, 0.02, 0.03, 0.04, -0.03])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--fps", type=float, default=10.0)
    args = ap.parse_args(argv)
    import cv2  # noqa: F401  (before Open3D / pycolmap: see the project brief's known traps)

    from agent.drivers.sim.greenhouse import GreenhouseScene
    from host.mapping import evaluate
    from host.mapping import pipeline as mp
    from host.mapping.frames import greenhouse_stream
    from host.mapping.trajectory_checks import pass_consistency, with_heading_drift

    scene = GreenhouseScene(args.seed)
    opt = mp.MappingOptions(seed=args.seed)
    frames = greenhouse_stream(scene, args.fps, args.width, args.height)
    tracker, metas, fx = mp._track(frames, int(scene.duration_s() * args.fps), opt, mp.Timer(), "drift")
    result = mp.map_tracked(tracker, metas, fx, opt, "drift")
    to_row = np.asarray(result.summary["map_to_row"])
    ref = np.array([m["ground_truth"]["cam_to_world"] for m in metas], float)
    traj, K = tracker.traj, tracker.K
    keyframes = traj.keyframes
    print(f"seed {args.seed}, {args.width}x{args.height} at {args.fps:g} fps; limit: half offset "
          f"{opt.passes.limit_m} m; goal: RMSE {0.05} m")  # fmt: skip
    print(f"{'rate deg/s':>10} {'true RMSE m':>12} {'x baseline':>10} {'half offset m':>14} {'mismatched':>10} "
          f"{'verdict':>8} {'right':>6}")  # fmt: skip
    base = None
    for rate in [0.0, *args.rates]:
        row_kfs = [type(k)(k.index, k.t_s, to_row @ k.pose, k.color, k.depth_mm, k.path_m) for k in keyframes]
        moved = with_heading_drift(row_kfs, rate)
        traj.keyframes = [type(k)(k.index, k.t_s, np.linalg.inv(to_row) @ k.pose, k.color, k.depth_mm, k.path_m)
                          for k in moved]  # fmt: skip
        rmse = evaluate.trajectory_error(np.asarray(traj.times), traj.frame_poses(), ref)["rmse_m"]
        check = pass_consistency(traj.keyframes, K, to_row, opt.passes)
        base = base or rmse
        right = (rmse > 0.05) == (not check["passed"])
        print(f"{rate:>10.3f} {rmse:>12.4f} {rmse / base:>10.2f} {_f(check.get('half_offset_m')):>14} "
              f"{_f(check.get('mismatched_stems')):>10} {'pass' if check['passed'] else 'FAIL':>8} "
              f"{'yes' if right else 'no':>6}")  # fmt: skip
    traj.keyframes = keyframes
    return 0


def _f(v) -> str:
    return "n/a" if v is None else str(v)


if __name__ == "__main__":
    sys.exit(main())
