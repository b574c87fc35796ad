"""Stem-diameter benchmark: synthetic stereo scans and the simulated stems scene against their truth.

    python bench/stem_bench.py [--synthetic 40] [--scenes 6]

Synthetic: front-half cylinders 0.38 m from a 1000 px / 38 mm stereo camera, 0.25 px disparity noise
(~1 mm in depth), a leaf or a collar in or near the band for 80 % of them, 2 % outliers; diameters
9-35 mm. Simulated: the ray-cast stems scene (agent.drivers.sim.scene, 5 stems per seed) rendered as a
rectified pair, then the full chain: SGBM stereo (host.stereo), colour rules, ground plane, clusters,
per-stem fit. "time/stem" is measure_stem (filtering + fitting) on this machine, which is shared.
"field 2048" repeats the simulated chain at the field rig's 2048x1536 (f = 1600 px, same viewpoint).
Both the final diameters and the geometric-distance ones (before the ray-error refinement) are shown.
Goals: MAE <= 1.0 mm, <= 0.5 s per stem.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
import structlog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: bench.* and host.*

from bench.stems_validation import render_stems_pair, stereo_of_pair, synthetic_stem_scan
from host.stems import match_to_truth, measure_stem, measure_stems_in_cloud


def _summary(
    name: str, truth: list[float], final: list[float], geometric: list[float], seconds: list[float]
) -> bool:
    truth, final, geometric = (np.asarray(v) * 1000 for v in (truth, final, geometric))
    error, geometric_error = final - truth, geometric - truth
    mae = float(np.mean(np.abs(error)))
    r = float(np.corrcoef(truth, final)[0, 1]) if len(truth) > 2 else float("nan")
    per_stem = float(np.mean(seconds))
    print(
        f"{name:10s} n={len(truth):3d}  MAE {mae:.3f} mm  RMSE {np.sqrt(np.mean(error**2)):.3f} mm"
        f"  bias {error.mean():+.3f} mm  max {np.abs(error).max():.3f} mm  r {r:.4f}"
        f"  | geometric only: MAE {np.mean(np.abs(geometric_error)):.3f} bias {geometric_error.mean():+.3f}"
        f"  | time/stem {per_stem:.3f} s (max {max(seconds):.3f})"
    )
    return mae <= 1.0 and per_stem <= 0.5


def synthetic(count: int, seed: int) -> bool:
    rng = np.random.default_rng(seed)
    truth, final, geometric, seconds, kinds = [], [], [], [], []
    for _ in range(count):
        diameter = rng.uniform(0.009, 0.035)
        scan = synthetic_stem_scan(diameter, rng)
        start = time.perf_counter()
        fit = measure_stem(scan["points"], scan["ground_normal"], scan["ground_d"])
        seconds.append(time.perf_counter() - start)
        truth.append(diameter)
        final.append(fit.diameter_m)
        geometric.append(fit.diameter_geometric_m)
        kinds.append(scan["attachment"])
    ok = _summary("synthetic", truth, final, geometric, seconds)
    for kind in ("none", "leaf", "collar"):
        chosen = [i for i, k in enumerate(kinds) if k == kind]
        if chosen:
            errors = np.abs(np.array(final)[chosen] - np.array(truth)[chosen]) * 1000
            print(
                f"  with {kind:6s}: n={len(chosen):2d} MAE {errors.mean():.3f} mm max {errors.max():.3f} mm"
            )
    return ok


def simulated(scenes: int, name: str = "simulated", size=None, focal_px=None) -> bool:
    truth, final, geometric, seconds = [], [], [], []
    missing, stereo_time = 0, []
    for seed in range(scenes):
        pair = render_stems_pair(seed, size=size, focal_px=focal_px)
        start = time.perf_counter()
        stereo = stereo_of_pair(pair, (0.25, 0.8))
        stereo_time.append(time.perf_counter() - start)
        scan = measure_stems_in_cloud(stereo.points, stereo.colors)
        stems = pair["truth"]["stems"]
        matches = match_to_truth([f.centre_m for f in scan.fits], stems, pair["world_to_cam"])
        missing += len(stems) - len({m["name"] for m in matches if m is not None})
        for fit, match in zip(scan.fits, matches, strict=True):
            if match is None:
                continue
            truth.append(match["diameter_m"])
            final.append(fit.diameter_m)
            geometric.append(fit.diameter_geometric_m)
            seconds.append(fit.seconds)
    ok = _summary(name, truth, final, geometric, seconds)
    width, height = pair["intrinsics"]["width"], pair["intrinsics"]["height"]
    print(
        f"  {scenes} scenes, {len(truth)} stems measured, {missing} truth stems not found;"
        f" f = {pair['intrinsics']['fx']:.0f} px, stereo {np.mean(stereo_time):.2f} s per {width}x{height} pair"
    )
    return ok and missing == 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--synthetic", type=int, default=40, help="synthetic stems")
    parser.add_argument("--scenes", type=int, default=6, help="simulated scenes (5 stems each)")
    parser.add_argument(
        "--field-scenes",
        type=int,
        default=2,
        help="simulated scenes at the field rig's 2048x1536 (f = 1600 px)",
    )
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    ok = synthetic(args.synthetic, args.seed)
    ok &= simulated(args.scenes)
    if args.field_scenes:
        ok &= simulated(args.field_scenes, "field 2048", size=(2048, 1536), focal_px=1600.0)
    print(f"goals (MAE <= 1.0 mm, <= 0.5 s per stem, every stem found): {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
