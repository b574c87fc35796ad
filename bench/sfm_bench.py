"""Benchmark of the turntable pipeline: wall time per stage next to a plain pycolmap run on the same
images in the same process, and the accuracy table against ground truth.

    python bench/sfm_bench.py [--views 24] [--scale 1.0] [--skip-plant] [--skip-temple]

What it does:
1. renders a simulated tuber run (24 views, 15 deg steps, 1280x720) into a temporary run folder
   (rendering is not timed);
2. runs ``host.turntable.process_turntable_run`` on it (masks, SfM, dense hull, traits) and prints the
   stage times;
3. runs plain pycolmap on the same images: ``extract_features`` + ``match_exhaustive`` +
   ``incremental_mapping`` with default options, and prints its times and the ratio of our SfM part to it
   (goal <= 1.2x) and our end-to-end time (goal <= 60 s on 2 cores);
4. accuracy: tuber volume / axes / area against the simulator's truth, plant height (potted plant run),
   Middlebury temple camera-centre error (ours and plain pycolmap's, after a similarity alignment).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import pycolmap

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from host.sfm import (  # noqa: E402
    Intrinsics,
    camera_centre,
    centre_errors,
    load_middlebury_cameras,
    run_sfm,
    similarity_fit,
)
from host.turntable import process_turntable_run, write_simulated_run  # noqa: E402


def plain_pycolmap(
    image_dir: Path, names: list[str], work: Path
) -> tuple[dict[str, float], pycolmap.Reconstruction | None]:
    """COLMAP with its default options: what a user would run without this project."""
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    database = work / "database.db"
    times = {}
    start = time.perf_counter()
    pycolmap.extract_features(database, image_dir, image_names=names, device=pycolmap.Device.cpu)
    times["features"] = time.perf_counter() - start
    start = time.perf_counter()
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    times["matching"] = time.perf_counter() - start
    start = time.perf_counter()
    models = pycolmap.incremental_mapping(database, image_dir, work)
    times["mapping"] = time.perf_counter() - start
    times["total"] = sum(times.values())
    best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
    return times, best


def _row(name: str, value: str, goal: str = "") -> None:
    print(f"  {name:<44} {value:>18}   {goal}")


def bench_tuber(root: Path, views: int, scale: float) -> dict:
    run = write_simulated_run(root, "tuber", seed=0, views=views, image_scale=scale, run_id="bench-tuber")
    names = sorted(p.relative_to(run).as_posix() for p in (run / "frames").glob("*.png"))
    start = time.perf_counter()
    summary = process_turntable_run(run)
    ours_total = time.perf_counter() - start
    sfm_stages = summary["sfm"]["stage_seconds"]
    ours_sfm = sum(sfm_stages.values())
    plain_times, plain_model = plain_pycolmap(run, names, root / "plain")
    print(
        f"\nTuber turntable run: {views} views at {int(1280 * scale)}x{int(720 * scale)}, "
        f"{os.cpu_count()} cores"
    )
    print("  stage times, ours (s):")
    for stage, seconds in summary["stage_seconds"].items():
        _row(stage, f"{seconds:.2f}")
    for stage, seconds in sfm_stages.items():
        _row(f"  sfm/{stage}", f"{seconds:.2f}")
    print("  plain pycolmap, default options (s):")
    for stage, seconds in plain_times.items():
        _row(stage, f"{seconds:.2f}")
    ratio = ours_sfm / plain_times["total"]
    _row("SfM ours / plain pycolmap", f"{ratio:.2f}x", "goal <= 1.2x")
    _row("end to end ours (masks+SfM+dense+traits)", f"{ours_total:.1f} s", "goal <= 60 s")
    registered_plain = plain_model.num_reg_images() if plain_model else 0
    _row("registered views ours / plain", f"{summary['sfm']['registered']} / {registered_plain}")
    if plain_model:
        _row("plain pycolmap reprojection error", f"{plain_model.compute_mean_reprojection_error():.3f} px")
    _row("ours reprojection error", f"{summary['sfm']['mean_reprojection_px']:.3f} px")
    _row("ours mean track length", f"{summary['sfm']['mean_track_length']:.2f}")
    return {"summary": summary, "ratio": ratio, "total_s": ours_total, "plain": plain_times}


def bench_plant(root: Path, views: int, scale: float) -> dict:
    run = write_simulated_run(
        root, "potted_plant", seed=0, views=views, image_scale=scale, run_id="bench-plant"
    )
    start = time.perf_counter()
    summary = process_turntable_run(run)
    return {"summary": summary, "total_s": time.perf_counter() - start}


def bench_temple(data: Path, root: Path) -> dict:
    folder = data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)
    k = calibrations[names[0]]
    start = time.perf_counter()
    ours = run_sfm(folder, names, Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], 640, 480))
    ours_s = time.perf_counter() - start
    errors = centre_errors(ours, truth)
    plain_times, plain = plain_pycolmap(folder, names, root / "plain-temple")
    plain_errors = None
    if plain is not None:
        reg = [plain.images[i] for i in plain.reg_image_ids()]
        estimated = np.array([im.projection_center() for im in reg])
        expected = np.array([camera_centre(truth[im.name]) for im in reg])
        fit = similarity_fit(estimated, expected)
        plain_errors = {
            "registered": len(reg),
            "mean_m": float(fit.residuals.mean()),
            "max_m": float(fit.residuals.max()),
        }
    return {"ours": errors, "ours_s": ours_s, "plain": plain_errors, "plain_s": plain_times["total"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--scale", type=float, default=1.0, help="image size factor (1.0 = 1280x720)")
    parser.add_argument("--skip-plant", action="store_true")
    parser.add_argument("--skip-temple", action="store_true")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="phenorig-sfm-bench-"))
    figures: dict = {}
    try:
        tuber = bench_tuber(root, args.views, args.scale)
        figures["tuber"] = {k: v for k, v in tuber.items() if k != "summary"}
        figures["tuber"]["truth_check"] = tuber["summary"].get("truth_check")
        print("\nAccuracy against ground truth")
        check = tuber["summary"]["truth_check"]
        _row("tuber volume error", f"{check['volume_rel_error'] * 100:+.2f} %", "goal within 2 %")
        _row("tuber surface area error", f"{check['area_rel_error'] * 100:+.2f} %")
        for i in range(3):
            _row(
                f"tuber axis {i} length error",
                f"{check[f'axis{i}_error_m'] * 1e3:+.2f} mm",
                "goal within 1 mm",
            )
        if not args.skip_plant:
            plant = bench_plant(root, args.views, args.scale)
            check = plant["summary"]["truth_check"]
            figures["plant"] = {"total_s": plant["total_s"], "truth_check": check}
            _row(
                "plant height above turntable error",
                f"{check['height_above_turntable_error_m'] * 1e3:+.2f} mm",
                "goal within 3 mm",
            )
            if "height_above_rim_error_m" in check:
                _row("plant height above pot rim error", f"{check['height_above_rim_error_m'] * 1e3:+.2f} mm")
            _row("plant width (max horizontal extent) error", f"{check['width_error_m'] * 1e3:+.2f} mm")
            _row("plant run end to end", f"{plant['total_s']:.1f} s")
        if not args.skip_temple:
            temple = bench_temple(args.data, root)
            figures["temple"] = {k: v for k, v in temple.items()}
            figures["temple"]["ours"] = {k: v for k, v in temple["ours"].items() if k != "per_image_m"}
            ours = temple["ours"]
            _row(
                "temple centre error ours mean / max",
                f"{ours['mean_m'] * 1e3:.2f} / {ours['max_m'] * 1e3:.2f} mm",
                "goal mean < 2 mm",
            )
            _row("temple views registered ours", f"{ours['compared']} / 16")
            if temple["plain"]:
                plain = temple["plain"]
                _row(
                    "temple centre error plain pycolmap mean / max",
                    f"{plain['mean_m'] * 1e3:.2f} / {plain['max_m'] * 1e3:.2f} mm",
                )
                _row("temple views registered plain pycolmap", f"{plain['registered']} / 16")
            _row("temple SfM time ours / plain", f"{temple['ours_s']:.1f} / {temple['plain_s']:.1f} s")
        if args.json:
            args.json.write_text(json.dumps(figures, indent=2, default=float))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
