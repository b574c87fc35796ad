"""Accuracy and time of the turntable pipeline without a camera pose, next to the posed pipeline on the
same simulated potted plant in the same run (the baseline).

    python bench/scale_bench.py [--scale 0.5] [--seeds 0,1]

For each seed it renders the potted plant (24 views, half size by default) and runs
``process_turntable_run`` three times: with the camera pose (baseline), without it scaled by the pot
prior (rim diameter and height from the truth), and without it scaled by four ArUco markers composed
onto the table top (tests/host/test_scale.py's composition). It prints the plant-height errors against
the simulator's truth, the camera-to-axis distance the pose-less runs recover (truth 0.6 m), and the
seconds of each run with their ratio to the baseline.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from host.scale import ScalePrior  # noqa: E402
from host.turntable import TurntableOptions, process_turntable_run, write_simulated_run  # noqa: E402
from tests.host.test_scale import MARKER_M, _print_table_markers  # noqa: E402


def _one(run: Path, options: TurntableOptions | None) -> tuple[dict, float]:
    start = time.perf_counter()
    summary = process_turntable_run(run, options)
    return summary, time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scale", type=float, default=0.5, help="image scale (default 0.5, as the tests)")
    parser.add_argument("--seeds", default="0", help="comma-separated scene seeds")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="scale-bench-") as tmp:
        for seed in (int(s) for s in args.seeds.split(",")):
            posed = write_simulated_run(
                Path(tmp), "potted_plant", seed=seed, views=24, image_scale=args.scale, run_id=f"posed-{seed}"
            )
            bare = write_simulated_run(
                Path(tmp),
                "potted_plant",
                seed=seed,
                views=24,
                image_scale=args.scale,
                run_id=f"no-pose-{seed}",
                camera_pose=False,
            )
            marked = write_simulated_run(
                Path(tmp),
                "potted_plant",
                seed=seed,
                views=24,
                image_scale=args.scale,
                run_id=f"markers-{seed}",
                camera_pose=False,
            )
            _print_table_markers(marked)
            truth = json.loads((posed / "frames.jsonl").read_text().splitlines()[0])["ground_truth"]
            pot = ScalePrior(
                pot_diameter_m=truth["pot"]["top_diameter_m"], pot_height_m=truth["pot"]["height_m"]
            )
            cases = [
                ("posed (baseline)", posed, None),
                ("pot prior", bare, TurntableOptions(scale_prior=pot)),
                ("markers", marked, TurntableOptions(scale_prior=ScalePrior(marker_length_m=MARKER_M))),
            ]
            baseline = None
            for name, run, options in cases:
                try:
                    summary, seconds = _one(run, options)
                except Exception as error:  # a bench reports every case, failures included
                    rows.append({"seed": seed, "case": name, "error": str(error)})
                    continue
                baseline = baseline or seconds
                check = summary.get("truth_check", {})
                row = {
                    "seed": seed,
                    "case": name,
                    "seconds": round(seconds, 1),
                    "time_vs_baseline": round(seconds / baseline, 2),
                    "height_error_mm": round(
                        check.get("height_above_turntable_error_m", float("nan")) * 1e3, 2
                    ),
                    "height_above_rim_error_mm": round(
                        check.get("height_above_rim_error_m", float("nan")) * 1e3, 2
                    ),
                }
                if "scale" in summary:
                    distance = summary["scale"]["scale"] * summary["sfm"]["turntable_rig"]["nominal_distance"]
                    row["camera_to_axis_m"] = round(distance, 4)
                    row["scale_rel_error"] = round(distance / 0.6 - 1.0, 4)
                    row["scale_spread"] = round(summary["scale"]["relative_spread"], 4)
                    row["rig"] = summary["sfm"]["turntable_rig"]["source"]
                rows.append(row)
    for row in rows:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
