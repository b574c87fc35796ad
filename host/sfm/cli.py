"""SfM products on disk (PLY, cameras, COLMAP model, PNG) and the ``python -m host sfm`` command."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.sfm.checks import assess_sfm, image_size
from host.sfm.geometry import camera_centre, centre_errors, load_middlebury_cameras
from host.sfm.model import Intrinsics, SfmOptions, SfmResult

log = structlog.get_logger()


def save_sfm_products(result: SfmResult, out_dir: Path, stem: str = "sparse") -> dict[str, Path]:
    """Write the sparse cloud (PLY), camera poses (JSON), COLMAP model and a PNG of cameras + points."""
    from host.cloud import write_ply

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    products = {"cloud": write_ply(out_dir / f"{stem}.ply", result.points, result.colors)}
    cameras = {
        "intrinsics": asdict(result.intrinsics),
        "cam_from_world": {n: p.tolist() for n, p in result.cam_from_world.items()},
        "summary": result.summary(),
    }
    products["cameras"] = out_dir / f"{stem}_cameras.json"
    products["cameras"].write_text(json.dumps(cameras, indent=1))
    model_dir = out_dir / f"{stem}_colmap"
    model_dir.mkdir(exist_ok=True)
    result.reconstruction.write_text(str(model_dir))
    products["model"] = model_dir
    products["picture"] = plot_sfm(result, out_dir / f"{stem}.png")
    return products


def plot_sfm(result: SfmResult, path: Path) -> Path:
    """Top and side views of the sparse points and the camera centres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = np.array([camera_centre(p) for p in result.cam_from_world.values()])
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, (i, j), title in zip(axes, [(0, 1), (0, 2)], ["top (x-y)", "side (x-z)"], strict=True):
        if len(result.points):
            ax.scatter(result.points[:, i], result.points[:, j], s=0.5, c=result.colors / 255.0)
        ax.scatter(centres[:, i], centres[:, j], s=12, c="red", marker="^", label="cameras")
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(loc="upper right")
    fig.suptitle(
        f"SfM: {len(result.cam_from_world)}/{len(result.image_names)} views, "
        f"{len(result.points)} points, {result.mean_reprojection_px:.2f} px"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def _sfm_parser() -> argparse.ArgumentParser:
    from host.cli_types import bounded_int, existing_dir, existing_file, finite_float

    parser = argparse.ArgumentParser(prog="python -m host sfm", description=main_sfm.__doc__)
    parser.add_argument("images_dir", type=existing_dir)
    parser.add_argument("--out", type=Path, help="products folder (default IMAGES_DIR/sfm)")
    parser.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels, or a JSON file with them (kept fixed)")
    parser.add_argument(
        "--middlebury-par",
        type=existing_file,
        help="Middlebury *_par.txt: take K from it and report camera-centre errors",
    )
    parser.add_argument("--masks-dir", type=existing_dir, help="folder of masks (non-zero = object)")
    parser.add_argument("--matching", choices=["auto", "exhaustive", "ring"], default="auto")
    parser.add_argument("--pattern", default="*.png", help="image file pattern (default *.png)")
    parser.add_argument(
        "--angles", type=existing_file, help="CSV image,angle_deg: the ring order of the views"
    )
    parser.add_argument("--angle-start", type=finite_float(-360, 360), help="angle of the first image (deg)")
    parser.add_argument(
        "--angle-step", type=finite_float(-359.99, 359.99), help="angle step in name order (deg)"
    )
    parser.add_argument("--seed", type=bounded_int(0, 2**31 - 1), default=0)
    return parser


def _ring_hint(options: SfmOptions, count: int, ordered_by_angles: bool) -> str:
    mode = options.matching
    why = "--matching ring"
    if mode == "auto":
        mode = "exhaustive" if count <= options.exhaustive_up_to else "ring"
        why = f"auto: {count} views > {options.exhaustive_up_to}"
    if mode != "ring" or ordered_by_angles:
        return ""
    return (
        f" [ring matching ({why}) pairs each view with its "
        f"neighbours in file-name order; if the names are not in angle order give --angles CSV (or "
        f"--angle-start/--angle-step), or use --matching exhaustive]"
    )


def main_sfm(argv: list[str]) -> int:
    """``python -m host sfm IMAGES_DIR``: reconstruct a folder of images; prints a JSON summary with
    ``trustworthy`` and ``quality``."""
    import host.sfm as sfm_package
    from host.files.inputs import angles_from_step, find_masks, read_angles, read_intrinsics

    parser = _sfm_parser()
    args = parser.parse_args(argv)
    names = sorted(p.name for p in args.images_dir.glob(args.pattern) if p.is_file())
    if not names:
        raise ReconstructionError(f"sfm/input: no images matching {args.pattern} in {args.images_dir}")
    truth = None
    width, height = image_size(args.images_dir / names[0])
    if args.middlebury_par:
        calibrations, truth = load_middlebury_cameras(args.middlebury_par)
        names = [n for n in names if n in truth]
        if not names:
            raise ReconstructionError(f"sfm/input: {args.middlebury_par} names none of the images")
        k = calibrations[names[0]]
        intrinsics = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)
    elif args.intrinsics:
        intrinsics = Intrinsics.from_dict(read_intrinsics(args.intrinsics, width, height))
    else:
        parser.error("give --intrinsics fx,fy,cx,cy or --middlebury-par FILE (intrinsics are kept fixed)")
    angles = None
    if args.angles:
        angles = read_angles(args.angles, names)
    elif (args.angle_start is None) != (args.angle_step is None):
        parser.error("--angle-start and --angle-step go together")
    elif args.angle_step is not None:
        angles = angles_from_step(names, args.angle_start, args.angle_step)
    if angles:  # the ring order comes from the angles, never from the names
        names = sorted(names, key=lambda n: angles[n])
    masks = find_masks(args.masks_dir, names, (height, width)) if args.masks_dir else None
    options = SfmOptions(matching=args.matching, seed=args.seed)
    try:
        # looked up on the package, so that host.sfm.run_sfm is what runs (and what a test patches)
        result = sfm_package.run_sfm(args.images_dir, names, intrinsics, masks=masks, options=options)
    except ReconstructionError as error:
        hint = _ring_hint(options, len(names), bool(angles)) if "registered" in str(error) else ""
        raise ReconstructionError(f"{error}{hint}") from None
    summary = result.summary()
    summary.update(assess_sfm(result, options))
    if angles:
        summary["angles_deg"] = {n: angles[n] for n in names}
    if truth is not None:
        errors = centre_errors(result, truth)
        summary["centre_error_vs_truth"] = {k: v for k, v in errors.items() if k != "per_image_m"}
    out_dir = args.out or (args.images_dir / "sfm")
    summary["products"] = {k: str(v) for k, v in save_sfm_products(result, out_dir).items()}
    (Path(out_dir) / "sfm_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, indent=1, default=str))
    return 0
