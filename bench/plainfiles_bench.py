"""Figures of the plain-file tools against a baseline measured in the same run.

    PYTHONPATH=. python bench/plainfiles_bench.py [--sfm]

- clouds: trait error of a georeferenced (UTM) plant cloud read in float64 with an offset vs the old
  float32 cast (baseline);
- leaf area: ratio to the true area for flat, holed and curved leaves, randomly or grid sampled;
- FLIR: byte order found on every shared radiometric JPEG, samples stored either way, with the recorded
  range vs the old median rule (baseline);
- ``--sfm``: the focal-consistency figure on the Middlebury temple ring for 0.8x, 1x and 1.5x focal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"

from agent.drivers.flir import encode_flir_jpeg, read_flir_jpeg  # noqa: E402
from host.files.cloud_traits import leaf_area  # noqa: E402
from host.traits import plant_traits  # noqa: E402


def clouds() -> None:
    rng = np.random.default_rng(0)
    local = np.c_[rng.uniform(-0.15, 0.15, 20000), rng.uniform(-0.1, 0.1, 20000), rng.uniform(0, 0.6, 20000)]
    local[:, 2] += 0.001 * rng.standard_normal(20000)
    utm = local + np.array([512345.678, 5401234.567, 312.25])
    truth = plant_traits(local, base_z=float(local[:, 2].min()))
    ours = utm - np.floor(utm.min(axis=0))
    old = utm.astype(np.float32).astype(np.float64)
    for name, points in (("float64 + offset", ours), ("float32 cast (baseline)", old - old.min(axis=0))):
        try:
            traits = plant_traits(points, base_z=float(points[:, 2].min()))
        except Exception as error:  # noqa: BLE001  (the float32 baseline can collapse the hull)
            print(f"  {name:24s} fails: {str(error).splitlines()[0][:90]}")
            continue
        print(
            f"  {name:24s} height error {abs(traits['height_m'] - truth['height_m']) * 1e3:8.3f} mm, "
            f"width error {abs(traits['width_m'] - truth['width_m']) / truth['width_m']:7.2%}"
        )


def leaves() -> None:
    rng = np.random.default_rng(1)
    grid = np.mgrid[0:0.04:0.0005, 0:0.04:0.0005].reshape(2, -1).T
    random = np.c_[rng.uniform(0, 0.04, 4000), rng.uniform(0, 0.04, 4000)]
    xs = np.linspace(0, 0.0395, 20001)
    arc = np.trapezoid(np.sqrt(1 + (0.5 * np.cos(50 * xs)) ** 2), xs)
    cases = {
        "flat square, random": (np.c_[random, np.zeros(len(random))], 0.04**2),
        "flat square, grid": (np.c_[grid, np.zeros(len(grid))], 0.0395**2),
        "holed (r = 10 mm)": (None, 0.0395**2 - np.pi * 0.01**2),
        "curved (sine)": (np.c_[grid, 0.01 * np.sin(grid[:, 0] * 50)], arc * 0.0395),
    }
    holed = grid[np.hypot(grid[:, 0] - 0.02, grid[:, 1] - 0.02) > 0.01]
    cases["holed (r = 10 mm)"] = (np.c_[holed, np.zeros(len(holed))], cases["holed (r = 10 mm)"][1])
    for name, (points, area) in cases.items():
        print(f"  {name:22s} measured / true area {leaf_area(points) / area:6.3f}")


def flir() -> None:
    ok, preview = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    files = sorted(DATA.glob("flir_thermal_leaves/**/*.jpg"))
    ours = median_rule = total = 0
    for path in files:
        real = read_flir_jpeg(path)
        median = int(np.median(real.raw))  # what the old rule compared with (an ideal recorded median)
        for samples in ("<", ">"):
            data = encode_flir_jpeg(
                preview.tobytes(),
                real.raw,
                real.params,
                samples_byte_order=samples,
                raw_range=real.info["raw_value_range"],
            )
            ours += int(np.array_equal(read_flir_jpeg(data).raw, real.raw))
            candidates = (real.raw, real.raw.byteswap())
            recorded = real.info["raw_value_median"]  # the camera's own median, as the old rule used
            pick = min(candidates, key=lambda im: abs(float(np.median(im)) - recorded))
            median_rule += int(np.array_equal(pick, real.raw))
            total += 1
        del median
    print(
        f"  {len(files)} files x 2 sample orders: recorded range + smoothness right {ours}/{total}, "
        f"median rule (baseline) right {median_rule}/{total}"
    )


def sfm() -> None:
    from host.sfm import Intrinsics, assess_sfm, load_middlebury_cameras, run_sfm

    folder = DATA / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)
    k = calibrations[names[0]]
    for factor in (0.8, 1.0, 1.5):
        intrinsics = Intrinsics(k[0, 0] * factor, k[1, 1] * factor, k[0, 2], k[1, 2], 640, 480)
        result = run_sfm(folder, names, intrinsics)
        checks = {c["check"]: c for c in assess_sfm(result)["checks"]}
        focal = checks["focal_consistency"]
        print(
            f"  focal x{factor}: reprojection {result.mean_reprojection_px:.3f} px (passes), focal check "
            f"{focal['figure']:+.1%} -> {'passed' if focal['passed'] else 'FLAGGED'}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sfm", action="store_true", help="also the temple focal figures (about a minute)")
    args = parser.parse_args()
    print("georeferenced cloud traits:")
    clouds()
    print("leaf area:")
    leaves()
    print("FLIR byte order:")
    flir()
    if args.sfm:
        print("sfm focal consistency (Middlebury temple, 16 views):")
        sfm()


if __name__ == "__main__":
    main()
