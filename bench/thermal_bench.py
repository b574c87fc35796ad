"""Thermal bench: per-capture fusion time by stage on 2 cores, and the accuracy table.

    python bench/thermal_bench.py            # gantry resolution, 1280x720 colour + 384x288 thermal
    python bench/thermal_bench.py --quick    # 640x360 colour, fewer captures

Captures are simulated gantry captures (canopy scene, rectified stereo pair 60 mm apart, thermal camera
beside it) whose calibration is off from the true mount by a small drift, as after a knock. Accuracy is
against the simulator's truth: where each canopy point truly lies in the thermal image, its true
temperature and the scene's canopy CWSI. Baselines measured in the same run:

- speed: the stereo stage alone (``host.stereo.reconstruct_pair``) - the fusion's cost as a ratio of it;
- accuracy: the calibrated projection without the SSIM refinement, and the rig's planar method (thermal
  sampled through the single homography thermal -> left).

Also prints the FLIR decoder's MAE per reference image of the shared data (IRimage/FLIR Tools exports).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agent.drivers.sim.thermal import render_gantry_capture, thermal_from_colour_matrix  # noqa: E402
from host.sampling import sample_bilinear  # noqa: E402
from host.thermal import FusionGeometry, ThermalConfig, cwsi_values, process_capture  # noqa: E402

DRIFT = thermal_from_colour_matrix((0.002, 0.0, 0.0), (0.25, -0.2, 0.0))


def geometry_for(capture: dict, drift: np.ndarray) -> FusionGeometry:
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    believed = np.linalg.inv(drift) @ capture["thermal_from_left"]
    return FusionGeometry.from_calibrations(
        {
            "rectified": True,
            "image_size": [cc["width"], cc["height"]],
            "fx": cc["fx"],
            "cx": cc["cx"],
            "cy": cc["cy"],
            "baseline_m": capture["baseline_m"],
        },
        {
            "K": [[tc["fx"], 0, tc["cx"]], [0, tc["fy"], tc["cy"]], [0, 0, 1]],
            "dist": [0] * 5,
            "image_size": [tc["width"], tc["height"]],
            "R": believed[:3, :3].tolist(),
            "T": believed[:3, 3].tolist(),
        },
    )


def true_thermal_px(capture: dict, pixels: np.ndarray) -> np.ndarray:
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    rows, cols = pixels[:, 0], pixels[:, 1]
    z = capture["left_depth"][rows, cols]
    xyz = np.stack([(cols - cc["cx"]) / cc["fx"] * z, (rows - cc["cy"]) / cc["fy"] * z, z], axis=1)
    t = capture["thermal_from_left"]
    xt = xyz @ t[:3, :3].T + t[:3, 3]
    return np.stack(
        [tc["fx"] * xt[:, 0] / xt[:, 2] + tc["cx"], tc["fy"] * xt[:, 1] / xt[:, 2] + tc["cy"]], axis=1
    )


def evaluate(name: str, capture: dict, result, thermal_px: np.ndarray) -> dict:
    """Registration error, per-point temperature error and CWSI error of one way of sampling."""
    truth = capture["ground_truth"]["canopy"]
    err_px = np.linalg.norm(thermal_px - true_thermal_px(capture, result.pixels), axis=1)
    temps = sample_bilinear(capture["thermal"], thermal_px)
    ok = np.isfinite(temps)
    true_t = capture["left_temperature"][result.pixels[:, 0], result.pixels[:, 1]]
    cwsi, _, _ = cwsi_values(temps[ok], result.summary["t_wet_c"], result.summary["t_dry_c"])
    return {
        "method": name,
        "reg_median_px": float(np.median(err_px)),
        "reg_mean_px": float(err_px.mean()),
        "reg_p95_px": float(np.percentile(err_px, 95)),
        "temp_mae_c": float(np.mean(np.abs(temps[ok] - true_t[ok]))),
        "cwsi": float(cwsi.mean()),
        "cwsi_error": float(cwsi.mean() - truth["canopy_cwsi"]),
    }


def flir_table(shared: Path) -> list[tuple[str, str, float]]:
    from agent.drivers.flir import read_flir_jpeg

    rows = []
    base = shared / "flir_thermal_leaves"
    comp = base / "comparison_with_flir_tools"
    for jpg in sorted(comp.glob("*.jpg")):
        t = read_flir_jpeg(jpg).temperature()
        for kind, ref in (
            ("IRimage", comp / "text" / f"{jpg.stem}.txt"),
            ("FLIR Tools", comp / "csv" / f"{jpg.stem}.csv"),
        ):
            rows.append((jpg.stem, kind, float(np.mean(np.abs(t - np.loadtxt(ref, delimiter="\t"))))))
    leaves = base / "example_use_case" / "measurements_leaves_fixed_param"
    session = dict(
        emissivity=0.95,
        object_distance_m=4,
        atmospheric_temp_c=30.8,
        relative_humidity=45,
        reflected_temp_c=32,
    )  # results/parameters.csv
    for jpg in sorted(leaves.glob("*.jpg")):
        t = read_flir_jpeg(jpg).temperature(**session)
        rows.append(
            (
                jpg.stem,
                "IRimage",
                float(np.mean(np.abs(t - np.loadtxt(leaves / "text" / f"{jpg.stem}.txt", delimiter="\t")))),
            )
        )
    return rows


def measure_capture(seed: int, gantry: tuple, width: int, height: int, fx: float) -> dict:
    """One simulated capture fused: its stage timings, total and stereo-alone seconds, accuracy rows."""
    from host.stereo import reconstruct_pair

    capture = render_gantry_capture(seed, width=width, height=height, fx=fx, gantry_mm=gantry)
    geometry = geometry_for(capture, DRIFT)
    config = ThermalConfig()
    left_bgr = cv2.cvtColor(capture["left"], cv2.COLOR_RGB2BGR)
    right_bgr = cv2.cvtColor(capture["right"], cv2.COLOR_RGB2BGR)
    t0 = time.perf_counter()
    reconstruct_pair(
        left_bgr,
        right_bgr,
        focal_px=fx,
        baseline_m=capture["baseline_m"],
        cx=capture["colour_camera"]["cx"],
        cy=capture["colour_camera"]["cy"],
        match_depth_range_m=config.depth_range_m,
        depth_range_m=config.depth_range_m,
        use_filled=False,
    )
    stereo_alone = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = process_capture(
        capture["left"],
        capture["right"],
        capture["thermal"],
        geometry,
        capture["ground_truth"]["canopy"]["air_temp_c"],
        config,
    )
    total = time.perf_counter() - t0
    offset = np.array(result.registration.offset_px)
    pixels_xy = result.pixels[:, ::-1].astype(np.float64)
    planar = cv2.perspectiveTransform(
        pixels_xy.reshape(-1, 1, 2), np.linalg.inv(result.registration.homography)
    ).reshape(-1, 2)
    label = f"seed {seed} gantry {gantry[0]:+.0f},{gantry[1]:+.0f} mm"
    rows = []
    for method, px in (
        ("refined (ours)", result.thermal_px),
        ("no refinement", result.thermal_px - offset),
        ("homography (rig)", planar),
    ):
        row = evaluate(method, capture, result, px)
        row["capture"] = label
        row["truth_cwsi"] = capture["ground_truth"]["canopy"]["canopy_cwsi"]
        row["t_wet_error"] = result.summary["t_wet_c"] - capture["ground_truth"]["canopy"]["wet_ref_temp_c"]
        row["points"] = result.summary["points"]
        rows.append(row)
    return {"timings": result.summary["timings_s"], "total": total, "stereo": stereo_alone, "rows": rows}


def print_stages(stage_rows: list[dict], totals: list[float], stereo_alone: list[float]) -> None:
    stages = sorted({k for row in stage_rows for k in row})
    print("\nper-capture fusion time by stage (s, mean over captures):")
    for stage in stages:
        values = [row.get(stage, 0.0) for row in stage_rows]
        print(f"  {stage:18s} {np.mean(values):7.3f}")
    mean_total, mean_stereo = float(np.mean(totals)), float(np.mean(stereo_alone))
    print(
        f"  {'TOTAL':18s} {mean_total:7.3f}   (stereo stage alone, baseline: {mean_stereo:.3f} s; "
        f"fusion / stereo = {mean_total / mean_stereo:.2f}x)"
    )


def print_accuracy(accuracy: list[dict]) -> None:
    print("\naccuracy vs simulator truth (registration in thermal px; temperature MAE degC; CWSI error):")
    header = (
        f"  {'capture':28s} {'method':16s} {'reg med':>8s} {'reg mean':>8s} {'reg p95':>8s} "
        f"{'T MAE':>7s} {'CWSI':>7s} {'truth':>7s} {'error':>7s} {'T_wet err':>9s}"
    )
    print(header)
    for row in accuracy:
        print(
            f"  {row['capture']:28s} {row['method']:16s} {row['reg_median_px']:8.3f} {row['reg_mean_px']:8.3f} "
            f"{row['reg_p95_px']:8.3f} {row['temp_mae_c']:7.3f} {row['cwsi']:7.4f} {row['truth_cwsi']:7.4f} "
            f"{row['cwsi_error']:+7.4f} {row['t_wet_error']:+9.3f}"
        )
    ours = [r for r in accuracy if r["method"] == "refined (ours)"]
    planar = [r for r in accuracy if r["method"] == "homography (rig)"]
    unref = [r for r in accuracy if r["method"] == "no refinement"]
    print(
        f"\n  refined: mean registration {np.mean([r['reg_mean_px'] for r in ours]):.3f} px, worst |CWSI error| "
        f"{max(abs(r['cwsi_error']) for r in ours):.4f};  ratio of mean registration error "
        f"no-refinement/ours {np.mean([r['reg_mean_px'] for r in unref]) / np.mean([r['reg_mean_px'] for r in ours]):.1f}x, "
        f"homography/ours {np.mean([r['reg_mean_px'] for r in planar]) / np.mean([r['reg_mean_px'] for r in ours]):.1f}x"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="640x360 colour, two captures")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    cv2.setNumThreads(args.threads)
    width, height, fx = (640, 360, 500.0) if args.quick else (1280, 720, 1000.0)
    setups = (
        [(0, (0.0, 0.0, 0.0)), (1, (40.0, -30.0, 0.0))]
        if args.quick
        else [(0, (0.0, 0.0, 0.0)), (1, (40.0, -30.0, 0.0)), (2, (-30.0, 20.0, 0.0))]
    )
    print(
        f"thermal bench: colour {width}x{height}, thermal 384x288, {len(setups)} captures, "
        f"{args.threads} OpenCV threads, calibration drift 0.25/-0.2 deg + 2 mm"
    )
    measured = [measure_capture(seed, gantry, width, height, fx) for seed, gantry in setups]
    print_stages(
        [m["timings"] for m in measured], [m["total"] for m in measured], [m["stereo"] for m in measured]
    )
    print_accuracy([row for m in measured for row in m["rows"]])
    shared = REPO.parent / "shared" / "data"
    if shared.is_dir():
        print("\nFLIR decoder, mean absolute error per reference image (degC):")
        for name, kind, mae in flir_table(shared):
            print(f"  {name:22s} {kind:10s} {mae:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
