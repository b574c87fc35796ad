"""Throughput of ROS bag import and MCAP / Rerun export, against storing the same frames directly.

    python bench/ecosystem_bench.py [--sets 30] [--width 640 --height 360]

A ROS 2 bag (sqlite3, RealSense topic names: colour rgb8, aligned depth 16UC1, infra1/infra2 mono8,
camera_info each, a 200 Hz IMU) of ``--sets`` frame sets is written with rosbags; then, in the same run:

- baseline: the same frames stored straight into a run by the recorder's RunWriter (PNG, fsync);
- ``host import`` of the bag (two passes over the bag, decoding, the same RunWriter);
- ``host export --mcap`` of the imported run, and ``host import`` of that MCAP back;
- ``host export --rerun``.

Printed (JSON): seconds, frames per second, MB per second of bag, and the ratio of each time to the
baseline's (1.0 = as fast as storing the frames; import cannot beat it, it does the same and more).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _pair(width: int, height: int, rng: np.random.Generator) -> dict:
    """A textured stereo pair with a 20 px shift: the bench measures I/O, not matching."""
    left = rng.integers(0, 255, (height * 2, width * 2, 3), dtype=np.uint8)
    right = np.roll(left, -40, axis=1)
    k = {
        "width": width * 2,
        "height": height * 2,
        "fx": 1000.0,
        "fy": 1000.0,
        "cx": width - 0.5,
        "cy": height - 0.5,
    }
    return {"left": left, "right": right, "intrinsics": k}


def _baseline(root: Path, bag_run) -> float:
    from host.recorder import RunWriter
    from host.runs import load_run
    from tests.ecosystem.runs import store_frame

    run = load_run(bag_run)
    images = [(f, run.image(f)) for f in run.frames_of()]
    start = time.perf_counter()
    writer = RunWriter(root, "bench", "baseline")
    steps = len({f["step"] for f, _ in images})
    for frame, image in images:
        store_frame(writer, frame["step"], steps, len(images), frame["camera"], frame["stream"], image)
    writer.close()
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=30)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args()
    from agent.logs import setup_logging
    from host.bags import import_bag
    from host.export.mcap_out import export_mcap
    from host.export.rerun_out import export_rerun
    from tests.ecosystem.bags import write_realsense_bag

    setup_logging("warning", "auto")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        start = time.perf_counter()
        write_realsense_bag(root / "bag", _pair(args.width, args.height, rng), sets=args.sets)
        written_s = time.perf_counter() - start
        bag_mb = sum(p.stat().st_size for p in (root / "bag").iterdir()) / 1e6
        timings = {}
        start = time.perf_counter()
        run = Path(import_bag(root / "bag", root / "runs")["run"])
        timings["import_ros2_bag"] = time.perf_counter() - start
        start = time.perf_counter()
        export_mcap(run, root / "run.mcap")
        timings["export_mcap"] = time.perf_counter() - start
        start = time.perf_counter()
        import_bag(root / "run.mcap", root / "back", run_id="back")
        timings["import_mcap"] = time.perf_counter() - start
        start = time.perf_counter()
        export_rerun(run, root / "run.rrd")
        timings["export_rerun"] = time.perf_counter() - start
        baseline = _baseline(root / "base", run)
        frames = 4 * args.sets
        report = {
            "frames": frames,
            "size": f"{args.width}x{args.height}",
            "bag_mb": round(bag_mb, 1),
            "bag_written_s": round(written_s, 3),
            "baseline_runwriter": {"s": round(baseline, 3), "frames_per_s": round(frames / baseline, 1)},
        }
        for name, seconds in timings.items():
            report[name] = {
                "s": round(seconds, 3),
                "frames_per_s": round(frames / seconds, 1),
                "bag_mb_per_s": round(bag_mb / seconds, 1),
                "x_baseline": round(seconds / baseline, 2),
            }
        print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
