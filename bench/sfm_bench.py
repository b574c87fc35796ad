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
    image_dir: Path, names: list[str], work: Path, intrinsics: Intrinsics | None = None
) -> tuple[dict[str, float], pycolmap.Reconstruction | None]:
    """Plain COLMAP on the same images: exhaustive matching and incremental mapping, default options.

    Without ``intrinsics`` COLMAP self-calibrates one focal length per image (its default, labelled
    "self-calibrating"); with them it is what a user who knows the camera runs (the fair baseline):
    one PINHOLE camera with those parameters, never refined."""
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    database = work / "database.db"
    times = {}
    reader = pycolmap.ImageReaderOptions()
    mode = pycolmap.CameraMode.AUTO
    pipeline = pycolmap.IncrementalPipelineOptions()
    if intrinsics is not None:
        reader.camera_model = "PINHOLE"
        # COLMAP puts pixel centres at +0.5
        i = intrinsics
        reader.camera_params = f"{i.fx},{i.fy},{i.cx + 0.5},{i.cy + 0.5}"
        mode = pycolmap.CameraMode.SINGLE
        pipeline.ba_refine_focal_length = False
        pipeline.ba_refine_principal_point = False
        pipeline.ba_refine_extra_params = False
    start = time.perf_counter()
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=mode,
        reader_options=reader,
        device=pycolmap.Device.cpu,
    )
    times["features"] = time.perf_counter() - start
    start = time.perf_counter()
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    times["matching"] = time.perf_counter() - start
    start = time.perf_counter()
    models = pycolmap.incremental_mapping(database, image_dir, work, pipeline)
    times["mapping"] = time.perf_counter() - start
    times["total"] = sum(times.values())
    best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
    return times, best


FIXED = "plain pycolmap, fixed intrinsics"
SELF_CAL = "plain pycolmap, self-calibrating"


def _row(name: str, value: str, goal: str = "") -> None:
    print(f"  {name:<44} {value:>18}   {goal}")


def _run_intrinsics(run: Path) -> Intrinsics:
    """The colour camera's intrinsics as the run recorded them (what plain COLMAP is given)."""
    with open(run / "frames.jsonl") as fh:
        frame = json.loads(fh.readline())
    return Intrinsics.from_dict({"width": frame["width"], "height": frame["height"], **frame["intrinsics"]})


def bench_tuber(root: Path, views: int, scale: float) -> dict:
    run = write_simulated_run(root, "tuber", seed=0, views=views, image_scale=scale, run_id="bench-tuber")
    names = sorted(p.relative_to(run).as_posix() for p in (run / "frames").glob("*.png"))
    start = time.perf_counter()
    summary = process_turntable_run(run)
    ours_total = time.perf_counter() - start
    sfm_stages = summary["sfm"]["stage_seconds"]
    ours_sfm = sum(sfm_stages.values())
    fixed_times, fixed_model = plain_pycolmap(run, names, root / "plain-fixed", _run_intrinsics(run))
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
    for label, times in ((FIXED, fixed_times), (SELF_CAL, plain_times)):
        print(f"  {label} (s):")
        for stage, seconds in times.items():
            _row(stage, f"{seconds:.2f}")
    ratio_fixed = ours_sfm / fixed_times["total"]
    ratio = ours_sfm / plain_times["total"]
    _row("SfM ours / plain, fixed intrinsics", f"{ratio_fixed:.2f}x", "goal <= 1.0x")
    _row("SfM ours / plain, self-calibrating (old)", f"{ratio:.2f}x")
    _row("end to end ours (masks+SfM+dense+traits)", f"{ours_total:.1f} s", "goal <= 60 s")
    registered = [m.num_reg_images() if m else 0 for m in (fixed_model, plain_model)]
    _row(
        "registered views ours / fixed / self-cal",
        f"{summary['sfm']['registered']} / {registered[0]} / {registered[1]}",
    )
    for label, model in (("fixed", fixed_model), ("self-cal", plain_model)):
        if model:
            _row(
                f"plain pycolmap ({label}) reprojection error",
                f"{model.compute_mean_reprojection_error():.3f} px",
            )
    _row("ours reprojection error", f"{summary['sfm']['mean_reprojection_px']:.3f} px")
    _row("ours mean track length", f"{summary['sfm']['mean_track_length']:.2f}")
    return {
        "summary": summary,
        "ratio": ratio,
        "ratio_fixed": ratio_fixed,
        "total_s": ours_total,
        "plain": plain_times,
        "plain_fixed": fixed_times,
    }


def print_tuber_accuracy(check: dict) -> None:
    print("\nAccuracy against ground truth")
    _row("tuber volume error", f"{check['volume_rel_error'] * 100:+.2f} %", "goal within 2 %")
    _row("tuber surface area error", f"{check['area_rel_error'] * 100:+.2f} %")
    for i in range(3):
        _row(f"tuber axis {i} length error", f"{check[f'axis{i}_error_m'] * 1e3:+.2f} mm", "goal within 1 mm")


def bench_plant(root: Path, views: int, scale: float) -> dict:
    run = write_simulated_run(
        root, "potted_plant", seed=0, views=views, image_scale=scale, run_id="bench-plant"
    )
    start = time.perf_counter()
    summary = process_turntable_run(run)
    return {"summary": summary, "total_s": time.perf_counter() - start}


def _plain_centre_errors(model: pycolmap.Reconstruction | None, truth: dict) -> dict | None:
    if model is None:
        return None
    reg = [model.images[i] for i in model.reg_image_ids()]
    if len(reg) < 3:
        return {"registered": len(reg), "mean_m": float("nan"), "max_m": float("nan")}
    estimated = np.array([im.projection_center() for im in reg])
    expected = np.array([camera_centre(truth[im.name]) for im in reg])
    fit = similarity_fit(estimated, expected)
    return {
        "registered": len(reg),
        "mean_m": float(fit.residuals.mean()),
        "max_m": float(fit.residuals.max()),
    }


def bench_temple(data: Path, root: Path, repeat: int) -> dict:
    """Ours, plain fixed-intrinsics and plain self-calibrating COLMAP, interleaved ``repeat`` times;
    times are medians of the same run (the machine is shared), accuracy is from the last round."""
    folder = data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)
    k = calibrations[names[0]]
    intrinsics = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], 640, 480)
    seconds: dict[str, list[float]] = {"ours": [], "fixed": [], "selfcal": []}
    for _ in range(repeat):
        start = time.perf_counter()
        ours = run_sfm(folder, names, intrinsics)
        seconds["ours"].append(time.perf_counter() - start)
        fixed_times, fixed = plain_pycolmap(folder, names, root / "plain-temple-fixed", intrinsics)
        seconds["fixed"].append(fixed_times["total"])
        plain_times, plain = plain_pycolmap(folder, names, root / "plain-temple")
        seconds["selfcal"].append(plain_times["total"])
    return {
        "ours": centre_errors(ours, truth),
        "ours_s": float(np.median(seconds["ours"])),
        "ours_stages": ours.stage_seconds,
        "fixed": _plain_centre_errors(fixed, truth),
        "fixed_s": float(np.median(seconds["fixed"])),
        "fixed_stages": fixed_times,
        "plain": _plain_centre_errors(plain, truth),
        "plain_s": float(np.median(seconds["selfcal"])),
        "repeat": repeat,
    }


def print_temple(temple: dict) -> None:
    ours = temple["ours"]
    _row(
        "temple centre error ours mean / max",
        f"{ours['mean_m'] * 1e3:.2f} / {ours['max_m'] * 1e3:.2f} mm",
        "goal mean < 2 mm",
    )
    _row("temple views registered ours", f"{ours['compared']} / 16")
    for key, label in (("fixed", FIXED), ("plain", SELF_CAL)):
        plain = temple[key]
        if plain:
            _row(
                f"temple centre error {label} mean / max",
                f"{plain['mean_m'] * 1e3:.2f} / {plain['max_m'] * 1e3:.2f} mm",
            )
            _row(f"temple views registered {label}", f"{plain['registered']} / 16")
    fixed = temple["fixed"]
    if fixed and np.isfinite(fixed["mean_m"]):
        halved = ours["mean_m"] <= 0.5 * fixed["mean_m"]
        _row(
            "temple centre error ours / fixed (mean)",
            f"{ours['mean_m'] / fixed['mean_m']:.2f}",
            f"goal <= 0.5: {'met' if halved else 'NOT met'}",
        )
    stages = " ".join(f"{k}={v:.2f}" for k, v in temple["ours_stages"].items())
    _row("temple SfM stages ours (s, last round)", stages)
    stages = " ".join(f"{k}={v:.2f}" for k, v in temple["fixed_stages"].items() if k != "total")
    _row("temple stages plain fixed (s, last round)", stages)
    for key, label in (("fixed_s", FIXED), ("plain_s", SELF_CAL)):
        ratio = temple["ours_s"] / temple[key]
        goal = f"goal <= 1.0x: {'met' if ratio <= 1.0 else 'NOT met'}" if key == "fixed_s" else ""
        _row(
            f"temple SfM time ours / {label}",
            f"{temple['ours_s']:.1f} / {temple[key]:.1f} s = {ratio:.2f}x",
            goal,
        )
    _row("(medians of interleaved rounds)", str(temple["repeat"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--scale", type=float, default=1.0, help="image size factor (1.0 = 1280x720)")
    parser.add_argument("--skip-plant", action="store_true")
    parser.add_argument("--skip-temple", action="store_true")
    parser.add_argument("--skip-tuber", action="store_true")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved rounds on the temple")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="phenorig-sfm-bench-"))
    figures: dict = {}
    try:
        if not args.skip_tuber:
            tuber = bench_tuber(root, args.views, args.scale)
            figures["tuber"] = {k: v for k, v in tuber.items() if k != "summary"}
            figures["tuber"]["truth_check"] = tuber["summary"].get("truth_check")
            print_tuber_accuracy(tuber["summary"]["truth_check"])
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
            temple = bench_temple(args.data, root, args.repeat)
            figures["temple"] = {k: v for k, v in temple.items()}
            figures["temple"]["ours"] = {k: v for k, v in temple["ours"].items() if k != "per_image_m"}
            print_temple(temple)
        if args.json:
            args.json.write_text(json.dumps(figures, indent=2, default=float))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
