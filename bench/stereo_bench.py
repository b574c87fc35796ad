"""Stereo benchmark: Middlebury accuracy against a plain cv2.StereoSGBM baseline, and end-to-end time
at 1280x720 and 2048x1536 against the bare SGBM call, all measured in this run.

    python bench/stereo_bench.py [--data ../shared/data] [--repeat 3]

Accuracy is over each scene's nonocc mask: bad = share of |error| > 1 px, MAE in px, density = share
of the mask with an estimate. "raw" is our filtered but unfilled disparity (evaluated where valid),
"filled" the 100 % dense map. The baseline is OpenCV's stereo_match sample setting (blockSize 5,
P1/P2 = 8/32 * 3 * 5^2, disp12MaxDiff 1, uniqueness 10, speckle 100/32) on the colour images.
The same four scenes upscaled to 1280x720 (truth scaled with them) show the large-image path (above
0.5 MP: right view and left edge strip from the half-size pair), which the native sizes never take.
Timing, in wall and CPU seconds of the process (all threads; the goal is judged on the median over
rounds of each round's CPU ratio, its spread printed, as neighbours' load moves single figures): Middlebury
cones upscaled to each size (disparity range scaled with it), rectification from a calibration record
included (maps built once per rig, as in a run), PLY/PNG writing excluded; the bare
call is one StereoSGBM.compute with the same parameters on the same grey images.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import structlog

from host.stereo import (
    compute_disparity,
    evaluate_disparity,
    fill_disparity_holes,
    load_middlebury_scene,
    params_for_range,
    reconstruct_pair,
    rectify_pair,
    stereo_maps,
    textbook_sgbm,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GOAL_1280 = 1.5  # issue 21 (was 3x)


def accuracy_table(data: Path) -> bool:
    print("Middlebury v2, nonocc mask (bad = |err| > 1 px)")
    header = (
        f"{'scene':8s} | {'baseline bad':>12s} {'MAE':>6s} {'dens':>6s} | {'raw bad':>8s} {'MAE':>6s}"
        f" {'dens':>6s} | {'filled bad':>10s} {'MAE':>6s} {'dens':>6s} | raw<=base"
    )
    print(header)
    print("-" * len(header))
    all_ok = True
    for name in ("tsukuba", "venus", "teddy", "cones"):
        scene = load_middlebury_scene(data / "middlebury_stereo" / name)
        baseline = textbook_sgbm(scene.left, scene.right, scene.num_disparities)
        base = evaluate_disparity(baseline, np.isfinite(baseline), scene.truth, scene.nonocc)
        result = compute_disparity(
            scene.left, scene.right, params_for_range(scene.left, 0, scene.num_disparities)
        )
        raw = evaluate_disparity(result.disparity, result.valid, scene.truth, scene.nonocc)
        filled = evaluate_disparity(result.filled, np.ones_like(result.valid), scene.truth, scene.nonocc)
        ok = raw["bad_rate"] <= base["bad_rate"] and raw["mae"] <= base["mae"]
        all_ok &= ok
        print(
            f"{name:8s} | {base['bad_rate'] * 100:11.2f}% {base['mae']:6.3f} {base['density']:6.3f} |"
            f" {raw['bad_rate'] * 100:7.2f}% {raw['mae']:6.3f} {raw['density']:6.3f} |"
            f" {filled['bad_rate'] * 100:9.2f}% {filled['mae']:6.3f} {filled['density']:6.3f} | {ok}"
        )
    print(
        f"goal (raw no worse than baseline on every scene, filled 100 % dense): {'met' if all_ok else 'MISSED'}"
    )
    return all_ok


def accuracy_table_large(data: Path, width: int = 1280, height: int = 720) -> None:
    """The same scenes upscaled to the timed size (truth scaled with them): the large-image path
    (right view and left edge strip from the half-size pair) that the native sizes never take."""
    print(f"\nThe scenes upscaled to {width}x{height} (the timed path: half-size right view and left strip)")
    print(f"{'scene':8s} | {'raw bad':>8s} {'MAE':>6s} {'dens':>6s} | {'filled bad':>10s} {'MAE':>6s}")
    for name in ("tsukuba", "venus", "teddy", "cones"):
        scene = load_middlebury_scene(data / "middlebury_stereo" / name)
        scale = width / scene.left.shape[1]
        left, right = (
            cv2.resize(v, (width, height), interpolation=cv2.INTER_CUBIC) for v in (scene.left, scene.right)
        )
        truth = cv2.resize(scene.truth, (width, height), interpolation=cv2.INTER_NEAREST) * scale
        mask = cv2.resize(scene.nonocc.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
        count = int(np.ceil(scene.num_disparities * scale / 16)) * 16
        result = compute_disparity(left, right, params_for_range(left, 0, count))
        raw = evaluate_disparity(result.disparity, result.valid, truth, mask)
        filled = evaluate_disparity(result.filled, np.ones_like(result.valid), truth, mask)
        print(
            f"{name:8s} | {raw['bad_rate'] * 100:7.2f}% {raw['mae']:6.3f} {raw['density']:6.3f} |"
            f" {filled['bad_rate'] * 100:9.2f}% {filled['mae']:6.3f}"
        )


def _identity_rig(width: int, height: int, focal: float, baseline: float) -> dict:
    camera = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    dist = np.zeros(5)
    rotation, translation = np.eye(3), np.array([[-baseline], [0.0], [0.0]])
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        camera,
        dist,
        camera,
        dist,
        (width, height),
        rotation,
        translation,
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    side = {"K": camera.tolist(), "dist": dist.tolist()}
    return {
        "image_size": [width, height],
        "left": side,
        "right": side,
        "R1": r1.tolist(),
        "R2": r2.tolist(),
        "P1": p1.tolist(),
        "P2": p2.tolist(),
        "Q": q.tolist(),
        "baseline_m": baseline,
    }


def _timed_pair(scene, width: int, height: int):
    """(left, right, disparity count, params, calibration, maps) of the timed scene upscaled to a size
    (its disparity range scaled with it), behind an identity rig's rectification."""
    left = cv2.resize(scene.left, (width, height), interpolation=cv2.INTER_CUBIC)
    right = cv2.resize(scene.right, (width, height), interpolation=cv2.INTER_CUBIC)
    count = int(np.ceil(scene.num_disparities * width / scene.left.shape[1] / 16)) * 16
    calibration = _identity_rig(width, height, focal=1.4 * width, baseline=0.038)
    return left, right, count, params_for_range(left, 0, count), calibration, stereo_maps(calibration)


def timing_table(data: Path, repeat: int) -> bool:
    scene = load_middlebury_scene(data / "middlebury_stereo" / "cones")
    print("\nEnd-to-end time (rectify + SGBM + right-view check + speckle + median + fill + reproject)")
    print("CPU ratios are medians over the rounds of (end-to-end / bare SGBM of the same round)")
    print(
        f"{'size':>10s} {'disp':>5s} {'block':>5s} {'check':>5s} | {'bare SGBM':>9s} {'end-to-end':>10s}"
        f" {'ratio':>6s} | {'bare CPU':>9s} {'e2e CPU':>10s} {'ratio':>6s} | stages (wall)"
    )
    all_ok = True
    for width, height in ((1280, 720), (2048, 1536)):
        left, right, count, params, calibration, maps = _timed_pair(scene, width, height)
        grey_left, grey_right = (
            cv2.cvtColor(left, cv2.COLOR_BGR2GRAY),
            cv2.cvtColor(right, cv2.COLOR_BGR2GRAY),
        )
        bare, full, bare_cpu, full_cpu = [], [], [], []
        for _ in range(repeat):
            start, cpu = time.perf_counter(), time.process_time()
            params.matcher().compute(grey_left, grey_right)
            bare.append(time.perf_counter() - start)
            bare_cpu.append(time.process_time() - cpu)
            start, cpu = time.perf_counter(), time.process_time()
            products = reconstruct_pair(
                left, right, calibration=calibration, params=params, maps=maps, depth_range_m=(0.002, 100.0)
            )
            full.append(time.perf_counter() - start)
            full_cpu.append(time.process_time() - cpu)
        ratio = min(full) / min(bare)
        # each round's own ratio: both calls ran under the same neighbours' load
        cpu_ratios = sorted(f / b for f, b in zip(full_cpu, bare_cpu, strict=True))
        cpu_ratio = statistics.median(cpu_ratios)
        if width == 1280:
            # judged on CPU seconds (all threads): a shared machine moves wall-clock ratios by ~0.3
            all_ok &= cpu_ratio <= GOAL_1280
        stages = " ".join(f"{k[:-2]}={v:.3f}" for k, v in products.timings_s.items())
        check = "half" if params.half_right_check(width * height) else "full"
        print(
            f"{width:>5d}x{height:<4d} {count:5d} {params.block_size:5d} {check:>5s} | {min(bare):8.3f}s"
            f" {min(full):9.3f}s {ratio:6.2f} | {min(bare_cpu):8.3f}s {min(full_cpu):9.3f}s"
            f" {cpu_ratio:6.2f} | {stages}"
        )
        print(f"{'':>28s} CPU ratio spread over {repeat} rounds: {cpu_ratios[0]:.2f}-{cpu_ratios[-1]:.2f}")
    print(
        f"goal (end-to-end <= {GOAL_1280}x the bare SGBM call at 1280x720, CPU seconds): "
        f"{'met' if all_ok else 'MISSED'} (CPU: median of {repeat} rounds; wall: best of {repeat}, it moves by ~0.3 on a shared machine)"
    )
    return all_ok


def _cpu_rounds(stages: list, rounds: int) -> list[list[float]]:
    """CPU milliseconds of each stage in each round, the stages taking turns within a round (a load
    spike then hits one round of every stage, not every round of one stage)."""
    times: list[list[float]] = [[] for _ in stages]
    for _ in range(rounds):
        for i, (_, run) in enumerate(stages):
            cpu = time.process_time()
            run()
            times[i].append((time.process_time() - cpu) * 1e3)
    return times


def stage_table(data: Path, rounds: int, width: int = 1280, height: int = 720) -> None:
    """CPU milliseconds of each stage of the end-to-end path at one size (median over rounds, all
    threads), beside the bare SGBM call of the same parameters: where the time beyond it goes."""
    from host.stereo.disparity import _filtered, _match_both_ways, left_right_check
    from host.stereo.geometry import disparity_to_points
    from host.stereo.params import _grey, _sgbm_padded

    scene = load_middlebury_scene(data / "middlebury_stereo" / "cones")
    left, right, _, params, calibration, maps = _timed_pair(scene, width, height)
    rect_left, rect_right = rectify_pair(left, right, calibration, maps, grey_right=True)
    grey_left, grey_right = _grey(rect_left), _grey(rect_right)
    half = params.half_right_check(grey_left.size)
    fixed, right_map, scale = _match_both_ways(grey_left, grey_right, params, half)
    invalid = (params.min_disparity - 1) * 16
    tolerance = max(params.lr_max_diff, 2.0) if half else params.lr_max_diff

    def check():
        return left_right_check(
            np.multiply(fixed, np.float32(1 / 16), dtype=np.float32),
            right_map,
            fixed > invalid,
            np.isfinite(right_map),
            tolerance,
            scale,
        )

    checked = check()
    disparity, valid = _filtered(fixed, checked, params, grey_left.size)
    filled = fill_disparity_holes(disparity, valid, params.fill_max_window)
    ones = np.ones_like(valid)
    q = np.array(calibration["Q"])
    stages = [
        ("bare SGBM call (the baseline)", lambda: params.matcher().compute(grey_left, grey_right)),
        ("rectify (colour left, grey right)", lambda: rectify_pair(left, right, calibration, maps, True)),
        ("grey of the left view", lambda: _grey(rect_left)),
        (
            "SGBM left, unpadded (= the bare call)",
            lambda: _sgbm_padded(params, grey_left, grey_right, pad=False),
        ),
        (
            "SGBM left + half-size right + strip",
            lambda: _match_both_ways(grey_left, grey_right, params, half),
        ),
        ("left-right check", check),
        ("speckle + median + scale", lambda: _filtered(fixed, checked, params, grey_left.size)),
        ("hole filling", lambda: fill_disparity_holes(disparity, valid, params.fill_max_window)),
        ("reprojection + colours", lambda: disparity_to_points(filled, ones, q, rect_left, (0.002, 100.0))),
    ]
    print(
        f"\nWhere the CPU goes at {width}x{height} (ms, all threads, median of {rounds} interleaved"
        " rounds; share = median of each round's stage / bare SGBM)"
    )
    times = _cpu_rounds(stages, rounds)
    for (name, _), stage in zip(stages, times, strict=True):
        share = statistics.median(t / b for t, b in zip(stage, times[0], strict=True))
        print(f"  {name:<40s} {statistics.median(stage):8.1f} ms  {share:5.2f} of bare")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    accurate = accuracy_table(args.data)
    accuracy_table_large(args.data)
    stage_table(args.data, max(args.repeat, 5))
    fast = timing_table(args.data, args.repeat)
    return 0 if accurate and fast else 1


if __name__ == "__main__":
    raise SystemExit(main())
