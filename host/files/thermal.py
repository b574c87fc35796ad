"""``python -m host thermal-fuse LEFT RIGHT THERMAL --calibration FILE``: one capture, plain files.

LEFT/RIGHT: the colour pair (any image format; raw from the cameras, or already rectified when the
calibration is a rectified description). THERMAL: a float32 degC TIFF, a ``.npy`` matrix, or a FLIR
radiometric JPEG (decoded with its own parameters). CALIBRATION: a stereo calibration JSON with a
``thermal`` section (``python -m host calibrate`` then ``thermal calibrate``), or ``{"stereo": ...,
"thermal": ...}``; both validated against ``docs/schemas/``. The fusion is ``host.thermal.process_capture``.

A thermal frame must be temperatures: an 8-bit picture (a palette rendering) or kelvin values are
refused, since they would give plausible-looking but wrong CWSI.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from agent.errors import ReconstructionError

__all__ = ["read_thermal_degc", "read_colour", "main_thermal_fuse", "THERMAL_RANGE_C"]

THERMAL_RANGE_C = (-60.0, 150.0)  # plant and field scenes; a median above this is kelvin or counts


def read_colour(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ReconstructionError(f"thermal-fuse/input: {path} is not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_thermal_degc(path: Path) -> np.ndarray:
    """A 2-D float32 degC matrix from a TIFF/.npy/FLIR JPEG; refuses pictures, kelvin and counts."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        from agent.drivers.flir import read_flir_jpeg

        return read_flir_jpeg(path).temperature()
    if suffix == ".npy":
        try:
            matrix = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ReconstructionError(f"thermal-fuse/thermal: {path}: not a numpy matrix ({exc})") from None
    else:
        matrix = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if matrix is None:
            raise ReconstructionError(f"thermal-fuse/thermal: {path} is not a readable image")
    return check_thermal_degc(np.asarray(matrix), str(path))


def check_thermal_degc(matrix: np.ndarray, source: str) -> np.ndarray:
    if matrix.ndim != 2:
        raise ReconstructionError(
            f"thermal-fuse/thermal: {source} has shape {matrix.shape}: a thermal frame is one channel "
            f"of temperatures (a colour picture of a thermal image is no measurement)"
        )
    if matrix.dtype == np.uint8 or matrix.dtype == bool:
        raise ReconstructionError(
            f"thermal-fuse/thermal: {source} is 8-bit: a rendered picture, not temperatures (want float32 degC)"
        )
    if matrix.dtype.kind not in "fiu":
        raise ReconstructionError(f"thermal-fuse/thermal: {source} has non-numeric dtype {matrix.dtype}")
    values = matrix.astype(np.float32)
    finite = np.isfinite(values)
    if finite.mean() < 0.5:
        raise ReconstructionError(
            f"thermal-fuse/thermal: {source}: {1 - finite.mean():.0%} of pixels are NaN/inf"
        )
    median = float(np.median(values[finite]))
    low, high = THERMAL_RANGE_C
    if 200.0 <= median <= 400.0:
        raise ReconstructionError(
            f"thermal-fuse/thermal: {source}: median {median:.1f} looks like kelvin; want degC "
            f"(subtract 273.15)"
        )
    if not low <= median <= high:
        raise ReconstructionError(
            f"thermal-fuse/thermal: {source}: median {median:.1f} is no plant temperature in degC "
            f"({low:g}..{high:g}); raw counts or another unit?"
        )
    return values


def load_fusion_calibration(path: Path) -> tuple[dict, dict]:
    """(stereo, thermal) records of a calibration file, each validated against its schema."""
    from host.files.schemas import load_json, validate

    data = load_json(path, "fusion_calibration")
    stereo, thermal = (data["stereo"], data["thermal"]) if "stereo" in data else (data, data["thermal"])
    kind = "rectified_description" if stereo.get("rectified") else "stereo_calibration"
    validate(stereo, kind, f"{path}: stereo")
    validate(thermal, "thermal_calibration", f"{path}: thermal")
    return stereo, thermal


def _parser() -> argparse.ArgumentParser:
    from host.cli_types import existing_file, finite_float

    p = argparse.ArgumentParser(prog="python -m host thermal-fuse", description=__doc__.split("\n\n")[0])
    p.add_argument("left", type=existing_file)
    p.add_argument("right", type=existing_file)
    p.add_argument("thermal", type=existing_file, help="float32 degC TIFF, .npy or FLIR radiometric JPEG")
    p.add_argument(
        "--calibration", type=existing_file, required=True, help="stereo + thermal calibration JSON"
    )
    p.add_argument("--air-temp", type=finite_float(-40.0, 60.0, unit="degC"), required=True, help="degC")
    p.add_argument("--out", type=Path, help="products folder (default: beside LEFT, fused/)")
    p.add_argument("--stem", default="capture", help="file name stem of the products")
    return p


def main_thermal_fuse(argv: list[str]) -> int:
    """Fuse one triple; prints the capture summary (with ``trustworthy`` and ``quality``) as JSON."""
    from host.thermal import FusionGeometry, ThermalConfig, process_capture, save_capture_products

    args = _parser().parse_args(argv)
    stereo, thermal_record = load_fusion_calibration(args.calibration)
    geometry = FusionGeometry.from_calibrations(stereo, thermal_record)
    left, right = read_colour(args.left), read_colour(args.right)
    if left.shape != right.shape:
        raise ReconstructionError(
            f"thermal-fuse/input: left is {left.shape[1]}x{left.shape[0]}, right {right.shape[1]}x{right.shape[0]}"
        )
    thermal = read_thermal_degc(args.thermal)
    result = process_capture(left, right, thermal, geometry, args.air_temp, ThermalConfig())
    out = args.out or Path(args.left).parent / "fused"
    products = save_capture_products(result, Path(out), args.stem)
    flags = list(result.summary.get("flags", []))
    summary = {**result.summary, "quality": flags, "trustworthy": not flags, "products": products}
    (Path(out) / f"{args.stem}_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, indent=1, default=str))
    return 0
