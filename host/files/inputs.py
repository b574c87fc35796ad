"""What the plain-file commands read besides images: table angles, masks, intrinsics.

Angles: a CSV of ``image,angle_deg`` rows (a header row is allowed; ``#`` comments), or a start and a
step applied to the images in name order. The ring order of a capture always comes from the angles,
never from the file names.

Masks: for ``view_000.png`` the mask may be ``view_000.png`` (same name, another folder),
``view_000.png.png`` (COLMAP's convention), ``view_000_mask.png`` or ``view_000.png`` with any image
suffix; a mask folder that lacks some is refused with the names that were looked for.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from agent.errors import ReconstructionError

__all__ = ["read_angles", "angles_from_step", "find_masks", "read_intrinsics", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def read_angles(path: Path, names: Sequence[str]) -> dict[str, float]:
    """Table angle (degrees, mod 360) of every image in ``names`` from a CSV ``image,angle_deg``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ReconstructionError(f"angles: {path} is not a text CSV") from None
    angles: dict[str, float] = {}
    for number, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        row = [c.strip() for c in row]
        if not row or not row[0] or row[0].startswith("#"):
            continue
        if len(row) < 2:
            raise ReconstructionError(f"angles: {path} line {number}: want 'image,angle_deg', got {row}")
        try:
            angle = float(row[1])
        except ValueError:
            if number == 1:  # header
                continue
            raise ReconstructionError(
                f"angles: {path} line {number}: angle {row[1]!r} is not a number"
            ) from None
        if not math.isfinite(angle) or abs(angle) > 3600:
            raise ReconstructionError(
                f"angles: {path} line {number}: angle {row[1]} is not a finite angle in degrees"
            )
        name = Path(row[0]).name
        if name in angles:
            raise ReconstructionError(f"angles: {path} line {number}: {name} is listed twice")
        angles[name] = angle % 360.0
    if not angles:
        raise ReconstructionError(f"angles: {path} has no 'image,angle_deg' rows")
    missing = [n for n in names if n not in angles]
    if missing:
        raise ReconstructionError(f"angles: {path} has no angle for {len(missing)} image(s): {missing[:5]}")
    return {n: angles[n] for n in names}


def angles_from_step(names: Sequence[str], start: float, step: float) -> dict[str, float]:
    """Angles ``start + i * step`` for the images in name order (a capture numbered in angle order)."""
    if not math.isfinite(start) or not math.isfinite(step) or step == 0 or abs(step) >= 360:
        raise ReconstructionError(f"angles: step {step} deg must be finite, non-zero and under 360")
    return {n: (start + i * step) % 360.0 for i, n in enumerate(sorted(names))}


def _mask_candidates(masks_dir: Path, name: str) -> list[Path]:
    stem = Path(name).stem
    names = [name, f"{name}.png", f"{stem}_mask.png", f"{stem}.mask.png"]
    names += [stem + suffix for suffix in IMAGE_SUFFIXES]
    seen, out = set(), []
    for candidate in names:
        if candidate not in seen:
            seen.add(candidate)
            out.append(masks_dir / candidate)
    return out


def find_masks(
    masks_dir: Path, names: Sequence[str], shape: tuple[int, int] | None = None
) -> dict[str, np.ndarray]:
    """Masks (non-zero = object) of every image; refuses missing, unreadable or wrong-size ones."""
    masks_dir = Path(masks_dir)
    if not masks_dir.is_dir():
        raise ReconstructionError(f"masks: {masks_dir} is not a folder")
    masks, missing = {}, []
    for name in names:
        path = next((c for c in _mask_candidates(masks_dir, name) if c.is_file()), None)
        if path is None:
            missing.append(name)
            continue
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ReconstructionError(f"masks: {path} is not a readable image")
        if shape is not None and mask.shape != shape:
            raise ReconstructionError(
                f"masks: {path} is {mask.shape[1]}x{mask.shape[0]}, the images are {shape[1]}x{shape[0]}"
            )
        masks[name] = mask
    if missing:
        tried = ", ".join(c.name for c in _mask_candidates(masks_dir, missing[0])[:5])
        raise ReconstructionError(
            f"masks: no mask in {masks_dir} for {len(missing)} of {len(names)} image(s), e.g. "
            f"{missing[0]} (looked for {tried}, ...)"
        )
    return masks


def read_intrinsics(text: str, width: int, height: int) -> dict[str, float]:
    """Intrinsics from ``fx,fy,cx,cy`` or a JSON file (``fx``, ``fy``, ``cx``, ``cy``, optional size; or
    an Open3D camera JSON with a column-major ``intrinsic_matrix``), checked against the image size."""
    path = Path(text)
    if path.suffix.lower() == ".json" or path.is_file():
        from host.files.schemas import load_json

        data = load_json(path)
        if isinstance(data, dict) and "intrinsic_matrix" in data:
            m = data["intrinsic_matrix"]
            if not isinstance(m, list) or len(m) != 9:
                raise ReconstructionError(f"intrinsics: {path}: intrinsic_matrix: want 9 numbers")
            data = {
                "fx": m[0],
                "fy": m[4],
                "cx": m[6],
                "cy": m[7],
                "width": data.get("width"),
                "height": data.get("height"),
            }
        if not isinstance(data, dict):
            raise ReconstructionError(f"intrinsics: {path}: want a JSON object with fx, fy, cx, cy")
        values = {}
        for key in ("fx", "fy", "cx", "cy"):
            value = data.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ReconstructionError(f"intrinsics: {path}: {key}: want a number, got {value!r}")
            values[key] = float(value)
        size = (data.get("width"), data.get("height"))
        if size != (None, None) and size != (width, height):
            raise ReconstructionError(
                f"intrinsics: {path} is for {size[0]}x{size[1]} images, the images are {width}x{height}"
            )
    else:
        parts = text.split(",")
        if len(parts) != 4:
            raise ReconstructionError(f"intrinsics: want fx,fy,cx,cy in pixels or a JSON file, got {text!r}")
        try:
            values = dict(zip(("fx", "fy", "cx", "cy"), (float(p) for p in parts), strict=True))
        except ValueError:
            raise ReconstructionError(f"intrinsics: {text!r}: fx,fy,cx,cy must be numbers") from None
    for key, value in values.items():
        if not math.isfinite(value):
            raise ReconstructionError(f"intrinsics: {key} = {value} is not finite")
    if not (values["fx"] > 0 and values["fy"] > 0):
        raise ReconstructionError(f"intrinsics: fx, fy must be > 0 px, got {values['fx']}, {values['fy']}")
    if not (0 <= values["cx"] < width and 0 <= values["cy"] < height):
        raise ReconstructionError(
            f"intrinsics: principal point ({values['cx']}, {values['cy']}) lies outside the {width}x{height} image"
        )
    if values["fx"] > 100 * width:
        raise ReconstructionError(
            f"intrinsics: fx = {values['fx']} px is not a focal length in pixels (mm given?)"
        )
    return {**values, "width": width, "height": height}
