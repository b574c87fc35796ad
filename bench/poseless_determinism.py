"""Does the pose-less plant pipeline give the same answer twice on the same input? One varied
``potted_plant`` seed is rendered once (no camera pose), then processed ``--runs`` times; each run's
figures at every stage (features, verified matches, registered views, the rig's angles, the table,
the refuted points, the scale and its spread, the verdict) are printed side by side with the first
run's, and the CPU seconds of each run.

    nice -n 5 env PYTHONPATH=. python bench/poseless_determinism.py --seed 3014 --runs 2
    nice -n 5 env PYTHONPATH=. python bench/poseless_determinism.py --seed 3014 --threads -1
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from structlog.testing import capture_logs  # noqa: E402

from agent.errors import ReconstructionError  # noqa: E402
from host.scale import ScalePrior  # noqa: E402
from host.turntable import TurntableOptions, process_turntable_run, write_simulated_run  # noqa: E402


def run_figures(run: Path, options: TurntableOptions) -> dict:
    """The figures one pose-less run leaves at each stage (None where it was refused)."""
    cpu = time.process_time()
    with capture_logs() as events:
        try:
            summary = process_turntable_run(run, options)
        except ReconstructionError as error:
            summary = None
            refusal = str(error)[:120]
    stages = _stage_figures(events)
    if summary is None:
        return {"verdict": f"refused: {refusal}", "cpu_s": round(time.process_time() - cpu, 1), **stages}
    sfm, scale = summary["sfm"], summary.get("scale", {})
    rig = sfm.get("turntable_rig", {})
    figures = {
        "verdict": "trusted" if summary["trustworthy"] else f"flagged ({len(summary['quality'])} reasons)",
        "registered": sfm.get("registered"),
        "sparse_points": sfm.get("points"),
        "rig_source": rig.get("source"),
        "rig_within_2px": sfm.get("rig_adjustment", {}).get("within_2px_after"),
        "refuted_share": sfm.get("refuted_dropped", {}).get("refuted_share"),
        "scale": scale.get("scale"),
        "scale_spread": scale.get("relative_spread"),
        "height_above_table_m": summary["traits"].get("height_above_turntable_m"),
        "cpu_s": round(time.process_time() - cpu, 1),
        **stages,
    }
    return figures


def _stage_figures(events: list[dict]) -> dict:
    """Every number the pipeline logged, keyed by the event's order and name: the first key that
    differs between two runs is where they diverged."""
    out = {}
    for index, event in enumerate(events):
        numbers = {
            k: round(v, 6) if isinstance(v, float) else v
            for k, v in event.items()
            if isinstance(v, int | float) and not isinstance(v, bool) and k not in ("seconds", "cpu_seconds")
        }
        if numbers:
            out[f"{index:03d} {event['event'][:40]}"] = numbers
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=3014)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument(
        "--threads", type=int, default=None, help="SfmOptions.num_threads (default: the pipeline's)"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="poseless-determinism-") as tmp:
        out = args.keep or Path(tmp)
        run = out / "sim-turntable" / f"potted_plant-{args.seed}-noprior"
        if not (run / "frames.jsonl").exists():
            run = write_simulated_run(
                out, "potted_plant", seed=args.seed, views=24, image_scale=1.0, varied=True,
                camera_pose=False, run_id=f"potted_plant-{args.seed}-noprior",
            )  # fmt: skip
        with (run / "frames.jsonl").open() as lines:
            pot = json.loads(lines.readline())["ground_truth"]["pot"]
        options = TurntableOptions(
            scale_prior=ScalePrior(pot_diameter_m=pot["top_diameter_m"], pot_height_m=pot["height_m"])
        )
        if args.threads is not None:
            options = replace(options, sfm=replace(options.sfm, num_threads=args.threads))
        runs = [run_figures(run, options) for _ in range(args.runs)]
    for key in sorted({k for figures in runs for k in figures}):
        values = [figures.get(key) for figures in runs]
        same = "" if key == "cpu_s" or all(v == values[0] for v in values) else "   <-- differs"
        print(f"{key:<22} " + " | ".join(str(v) for v in values) + same)
    scales = [r.get("scale") for r in runs if r.get("scale")]
    if len(scales) > 1:
        print(f"scale range over the runs: {(max(scales) / min(scales) - 1):.4%}")
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
