"""RGB-D frames of a conveyor stream, from a recorded run or from a plain folder of PNGs.

A frame is colour (RGB uint8), depth (uint16 mm, aligned to colour), the colour intrinsics and its capture
time. Plain folders hold ``color/*.png`` (or ``rgb/``) and ``depth/*.png`` paired by sorted name, and an
intrinsics JSON: ours (``{"fx", "fy", "cx", "cy", "width", "height"}``) or Open3D's camera JSON as the
RealSense tools write it (``intrinsic_matrix`` column-major, ``depth_scale`` units per metre).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.errors import ReconstructionError, StorageError
from host.runs import load_run, read_frame_file


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ReconstructionError(f"intrinsics: {name} must be a whole number, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise ReconstructionError(f"intrinsics: {name} must be a finite number, got {value!r}")
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise ReconstructionError(f"intrinsics: image size {self.width}x{self.height} outside 16..8192")
        if not (self.fx > 0 and self.fy > 0):
            raise ReconstructionError(f"intrinsics: focal lengths must be positive, got {self.fx}, {self.fy}")
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise ReconstructionError(
                f"intrinsics: principal point ({self.cx}, {self.cy}) lies outside the "
                f"{self.width}x{self.height} image"
            )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Intrinsics:
        """Ours (``width, height, fx, fy, cx, cy``) or Open3D's camera JSON (``intrinsic_matrix``
        column-major); strict types: no strings for numbers, no booleans, no NaN."""
        if not isinstance(data, dict):
            raise ReconstructionError(f"intrinsics: want a JSON object, got {type(data).__name__}")
        if "intrinsic_matrix" in data:  # Open3D PinholeCameraIntrinsic JSON: column-major 3x3
            k = data["intrinsic_matrix"]
            if not isinstance(k, list) or len(k) != 9:
                raise ReconstructionError("intrinsics: intrinsic_matrix needs 9 numbers (column-major)")
            data = {
                "width": data.get("width"),
                "height": data.get("height"),
                "fx": k[0],
                "fy": k[4],
                "cx": k[6],
                "cy": k[7],
            }
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if data.get(k) is None]
        if missing:
            raise ReconstructionError(f"intrinsics: need width, height, fx, fy, cx, cy (missing {missing})")
        return cls(data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"])

    def scaled(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates x/z (per column) and y/z (per row)."""
        xs = (np.arange(self.width, dtype=np.float32) - np.float32(self.cx)) / np.float32(self.fx)
        ys = (np.arange(self.height, dtype=np.float32) - np.float32(self.cy)) / np.float32(self.fy)
        return xs, ys


@dataclass
class RGBDFrame:
    index: int
    t_s: float
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray  # (H, W) uint16, 0 = no measurement
    intrinsics: Intrinsics
    meta: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        h, w = self.depth_mm.shape[:2]
        if self.depth_mm.ndim != 2 or self.depth_mm.dtype != np.uint16:
            raise ReconstructionError(
                f"frame {self.index}: depth must be uint16 mm, got {self.depth_mm.dtype}"
            )
        if self.color.shape != (h, w, 3) or self.color.dtype != np.uint8:
            raise ReconstructionError(
                f"frame {self.index}: colour {self.color.shape} does not match depth {h}x{w}"
            )
        if (self.intrinsics.width, self.intrinsics.height) != (w, h):
            raise ReconstructionError(
                f"frame {self.index}: intrinsics are for {self.intrinsics.width}x{self.intrinsics.height}, "
                f"the images are {w}x{h}"
            )


def run_frames(run_dir: Path) -> tuple[Iterator[RGBDFrame], int, dict[str, Any]]:
    """Colour + depth pairs of a recorded run (paired by trigger), in capture order, read lazily:
    (frames, how many, manifest)."""
    run = load_run(run_dir)
    by_trigger: dict[tuple, dict[str, dict]] = {}
    for f in run.frames:
        if f["stream"] in ("color", "depth"):
            by_trigger.setdefault((f["camera"], f.get("trigger_id"), f["step"]), {})[f["stream"]] = f
    pairs = [p for p in by_trigger.values() if {"color", "depth"} <= set(p)]
    if not pairs:
        raise ReconstructionError(f"{run_dir}: no colour + depth pairs in the run")
    pairs.sort(key=lambda p: (p["color"].get("capture_ns") or 0, p["color"]["step"]))
    t0 = pairs[0]["color"].get("capture_ns") or 0

    def frames() -> Iterator[RGBDFrame]:
        for i, p in enumerate(pairs):
            intr = p["color"].get("intrinsics") or p["depth"].get("intrinsics")
            if not intr:
                raise ReconstructionError(f"{run_dir}: frame {p['color']['file']} has no intrinsics")
            yield RGBDFrame(
                index=i,
                t_s=((p["color"].get("capture_ns") or t0) - t0) / 1e9,
                color=run.image(p["color"]),
                depth_mm=run.image(p["depth"]),
                intrinsics=Intrinsics.from_dict(intr),
                meta=p["color"],
            )

    return frames(), len(pairs), run.manifest


def _pick_dir(folder: Path, names: tuple[str, ...]) -> Path:
    for name in names:
        if (folder / name).is_dir():
            return folder / name
    raise StorageError(f"{folder}: no {' or '.join(n + '/' for n in names)} folder")


def depth_scale(raw: dict[str, Any], path: Path) -> float:
    """Depth units per metre of a folder's PNGs (Open3D's ``depth_scale``; 1000 = millimetres)."""
    value = raw.get("depth_scale", 1000.0)
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ReconstructionError(f"{path}: depth_scale must be a finite number, got {value!r}")
    if not 1.0 <= value <= 1e6:
        raise ReconstructionError(f"{path}: depth_scale {value:g} units per metre is outside 1..1e6")
    return float(value)


def folder_frames(
    folder: Path, fps: float = 30.0, intrinsics_file: Path | None = None
) -> Iterator[RGBDFrame]:
    """Frames of a plain folder (see the module docstring), lazily, at ``fps`` unless the depth JSON says."""
    if not (
        isinstance(fps, int | float) and not isinstance(fps, bool) and math.isfinite(fps) and 0 < fps <= 1000
    ):
        raise ReconstructionError(f"fps must be a number in (0, 1000], got {fps!r}")
    folder = Path(folder)
    colour_dir, depth_dir = _pick_dir(folder, ("color", "rgb", "colour")), _pick_dir(folder, ("depth",))
    colours, depths = sorted(colour_dir.glob("*.png")), sorted(depth_dir.glob("*.png"))
    if not colours or len(colours) != len(depths):
        raise StorageError(f"{folder}: {len(colours)} colour and {len(depths)} depth PNGs; they must pair up")
    path = intrinsics_file or next(
        (
            p
            for p in (
                folder / "intrinsic.json",
                folder / "intrinsics.json",
                folder / "realsense" / "intrinsic.json",
            )
            if p.exists()
        ),
        None,
    )
    if path is None:
        raise StorageError(f"{folder}: no intrinsic.json / intrinsics.json (or pass one)")
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise StorageError(f"{path}: cannot read intrinsics: {exc}") from None
    intr = Intrinsics.from_dict(raw)
    scale_mm = 1000.0 / depth_scale(raw, path)
    for i, (cp, dp) in enumerate(zip(colours, depths, strict=True)):
        depth = read_frame_file(dp)
        if depth.dtype != np.uint16:
            raise StorageError(f"{dp}: depth PNG must be 16-bit, got {depth.dtype}")
        if abs(scale_mm - 1.0) > 1e-4:
            depth = np.clip(depth * scale_mm + 0.5, 0, 65535).astype(np.uint16)
        colour = read_frame_file(cp)
        frame = RGBDFrame(i, i / fps, colour, depth, intr, {"file": str(cp.name)})
        frame.check()
        yield frame
