"""``python -m host turntable FOLDER``: the turntable pipeline on a plain folder of images.

Inputs a user has without a PhenoRig recorder: the images, the camera's intrinsics (``fx,fy,cx,cy`` or a
JSON file), the table angle of every image (a CSV ``image,angle_deg`` or a start and a step), and either
the camera's pose at table angle 0 (a JSON 4x4 ``world_to_cam`` in the turntable frame, metres, z up,
table top at z = 0) or a scale prior (the pot's size or printed markers). The products and traits are
those of ``host process`` on a recorded run (``host.turntable.process_turntable_views``): the same code,
fed from files. The ring order always comes from the angles, never from the file names.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.files.inputs import IMAGE_SUFFIXES, angles_from_step, read_angles, read_intrinsics

__all__ = ["load_folder_views", "read_camera_pose", "main_turntable"]


def read_camera_pose(path: Path) -> np.ndarray:
    """A 4x4 ``world_to_cam`` (rotation + translation in metres) from JSON: the matrix itself or
    ``{"world_to_cam": [[...], ...]}``; the rotation must be orthonormal."""
    from host.files.schemas import load_json

    data = load_json(path, "camera_pose")
    matrix = np.asarray(data["world_to_cam"] if isinstance(data, dict) else data, dtype=np.float64)
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3) or np.linalg.det(rotation) < 0:
        raise ReconstructionError(f"camera_pose: {path}: world_to_cam[:3, :3] is not a rotation")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise ReconstructionError(f"camera_pose: {path}: the last row of world_to_cam must be 0 0 0 1")
    distance = float(np.linalg.norm(matrix[:3, 3]))
    if not 0.01 <= distance <= 100.0:
        raise ReconstructionError(
            f"camera_pose: {path}: the camera is {distance:g} from the table origin; want metres (0.01-100)"
        )
    return matrix


def load_folder_views(
    folder: Path,
    intrinsics_text: str,
    angles: dict[str, float] | None = None,
    angles_csv: Path | None = None,
    start_step: tuple[float, float] | None = None,
    camera_pose: np.ndarray | None = None,
    pattern: str | None = None,
):
    """``TurntableView``s of the images in ``folder``, in table-angle order."""
    from host.sfm import Intrinsics
    from host.turntable import TurntableView

    folder = Path(folder)
    files = sorted(
        p for p in folder.glob(pattern or "*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
    )
    if len(files) < 3:
        raise ReconstructionError(f"turntable/input: {folder} holds {len(files)} image(s) (need at least 3)")
    names = [p.name for p in files]
    if angles is None:
        if angles_csv is not None:
            angles = read_angles(angles_csv, names)
        elif start_step is not None:
            angles = angles_from_step(names, *start_step)
        else:
            raise ReconstructionError("turntable/input: give the table angles (--angles CSV or --angle-step)")
    views, intrinsics, size = [], None, None
    for name in names:
        image = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if image is None:
            raise ReconstructionError(f"turntable/input: {folder / name} is not a readable image")
        if size is None:
            size = image.shape[:2]
            intrinsics = Intrinsics.from_dict(read_intrinsics(intrinsics_text, size[1], size[0]))
        elif image.shape[:2] != size:
            raise ReconstructionError(
                f"turntable/input: {name} is {image.shape[1]}x{image.shape[0]}, {names[0]} is "
                f"{size[1]}x{size[0]} (one camera at one resolution expected)"
            )
        views.append(
            TurntableView(
                name=name,
                angle_deg=float(angles[name]) % 360.0,
                image=cv2.cvtColor(image, cv2.COLOR_BGR2RGB),
                intrinsics=intrinsics,
                cam_from_world_at_zero=camera_pose,
                ground_truth=None,
            )
        )
    views.sort(key=lambda v: v.angle_deg)  # the ring order is the angles'
    return views


def _parser() -> argparse.ArgumentParser:
    from host.cli_types import existing_dir, existing_file, finite_float

    p = argparse.ArgumentParser(prog="python -m host turntable", description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=existing_dir, help="folder of the turntable images")
    p.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy in pixels, or a JSON file")
    p.add_argument("--angles", type=existing_file, help="CSV image,angle_deg (one row per image)")
    p.add_argument(
        "--angle-start", type=finite_float(-360, 360), default=None, help="deg (with --angle-step)"
    )
    p.add_argument(
        "--angle-step", type=finite_float(-359.99, 359.99), default=None, help="deg per image, in name order"
    )
    p.add_argument("--camera-pose", type=existing_file, help="JSON world_to_cam at table angle 0 (metres)")
    p.add_argument(
        "--scale-prior", metavar="SPEC", help="without a pose: pot=0.12x0.10 or marker=0.03:DICT_4X4_50"
    )
    p.add_argument("--kind", choices=("tuber", "plant"), help="what is on the table (default: from colours)")
    p.add_argument("--pattern", default=None, help="image file pattern (default: every image in FOLDER)")
    p.add_argument("--out", type=Path, help="products folder (default FOLDER/products)")
    return p


def main_turntable(argv: list[str]) -> int:
    """Run the turntable pipeline on a folder; prints the summary JSON (as ``host process``)."""
    from host.scale import parse_scale_prior
    from host.turntable import TurntableOptions, process_turntable_views

    parser = _parser()
    args = parser.parse_args(argv)
    if args.angles is None and args.angle_step is None:
        parser.error("give the table angles: --angles CSV, or --angle-step DEG [--angle-start DEG]")
    if args.angles is not None and args.angle_step is not None:
        parser.error("give --angles or --angle-step, not both")
    if args.camera_pose is None and args.scale_prior is None:
        parser.error("give --camera-pose JSON (metric, turntable frame) or --scale-prior SPEC")
    options = TurntableOptions(kind=args.kind)
    if args.scale_prior:
        options.scale_prior = parse_scale_prior(args.scale_prior)
    pose = read_camera_pose(args.camera_pose) if args.camera_pose else None
    start_step = None if args.angle_step is None else (args.angle_start or 0.0, args.angle_step)
    views = load_folder_views(args.folder, args.intrinsics, None, args.angles, start_step, pose, args.pattern)
    products = args.out or args.folder / "products"
    summary: dict[str, Any] = process_turntable_views(args.folder, views, products, options)
    summary["inputs"] = {
        "folder": str(args.folder),
        "angles_deg": {v.name: v.angle_deg for v in views},
        "camera_pose": None if pose is None else pose.tolist(),
        "scale_prior": args.scale_prior,
    }
    (Path(products) / "turntable_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, indent=2, default=str))
    return 0
