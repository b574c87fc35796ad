"""Calibration capture on the agent: light board detection and coverage bookkeeping.

Detection here only decides which frame sets to keep; the host calibrates from the full-resolution
frames with its own sub-pixel corners. So it is cheap: chessboard corners with ``CALIB_CB_FAST_CHECK``
(an image without a board is rejected in ~3 ms) on a grey image downscaled to ``detect_max_px``, or
ChArUco corners from the markers.

A view is described by its board outline in the reference image (the first image stream of the first
camera): centre (fractions of width and height), size = sqrt(outline area / image area), which grows
as the board comes nearer, and tilt = log ratios of opposite outline edges (a board turned about its
vertical axis has one side edge longer than the other). The coverage cell is (grid column, grid row,
size class, tilt class); ``CoverageTracker.accept`` is the engine's hook for the calibration plan.
"""

from __future__ import annotations

import bisect
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

# streams that never show a board (8-bit image streams are searched; depth and thermal are not)
_NON_IMAGE_STREAMS = {"depth", "thermal"}


# ------------------------------------------------------------------------------------------- detection
def to_gray(image: np.ndarray) -> np.ndarray:
    """Grey uint8 view of a frame (frames are RGB on the agent)."""
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 3:
        return image[:, :, 0]
    return image


def _downscaled(gray: np.ndarray, max_px: int) -> tuple[np.ndarray, float]:
    scale = min(1.0, max_px / max(gray.shape[:2]))
    if scale >= 1.0:
        return gray, 1.0
    return cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), scale


def find_board(image: np.ndarray, board: Any, max_px: int = 640) -> np.ndarray | None:
    """The board's outline (4, 2) in full-resolution pixels: the outer inner-corner quadrilateral
    (corner 0, end of the first row, last corner, start of the last row), or None if not found.

    ``board`` has ``kind``, ``columns``, ``rows`` (chessboard inner corners; ChArUco squares),
    ``square_mm``, ``marker_mm``, ``dictionary`` (the plan's ``CalibrationBoard``)."""
    small, scale = _downscaled(to_gray(image), max_px)
    if board.kind == "charuco":
        return _find_charuco(small, board, scale)
    pattern = (board.columns, board.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(small, pattern, flags=flags)
    if not found:
        return None
    grid = corners.reshape(board.rows, board.columns, 2) / scale
    return np.array([grid[0, 0], grid[0, -1], grid[-1, -1], grid[-1, 0]], np.float64)


def _find_charuco(small: np.ndarray, board: Any, scale: float, min_corners: int = 6) -> np.ndarray | None:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    target = cv2.aruco.CharucoBoard((board.columns, board.rows), board.square_mm, board.marker_mm, dictionary)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(target).detectBoard(small)
    if ids is None or len(ids) < min_corners:
        return None
    # ChArUco corner k sits at inner-grid (k mod (columns-1), k div (columns-1)); a homography from that
    # grid gives the whole board's outline even when part of it is hidden
    per_row = board.columns - 1
    ids = ids.reshape(-1)
    grid = np.stack([ids % per_row, ids // per_row], axis=1).astype(np.float32)
    homography, _ = cv2.findHomography(grid, corners.reshape(-1, 2).astype(np.float32))
    if homography is None:
        return None
    outline = np.array(
        [[0, 0], [per_row - 1, 0], [per_row - 1, board.rows - 2], [0, board.rows - 2]], np.float32
    ).reshape(-1, 1, 2)
    return cv2.perspectiveTransform(outline, homography).reshape(4, 2).astype(np.float64) / scale


@dataclass(frozen=True)
class ViewFeatures:
    """Where the board is in one image, in image fractions (see the module docstring)."""

    u: float
    v: float
    size: float
    tilt_x: float
    tilt_y: float

    @classmethod
    def of(cls, outline: np.ndarray, width: int, height: int) -> ViewFeatures:
        centre = outline.mean(axis=0)
        area = abs(cv2.contourArea(outline.astype(np.float32)))
        top, right, bottom, left = (
            float(np.linalg.norm(outline[(i + 1) % 4] - outline[i])) for i in range(4)
        )
        eps = 1e-6
        return cls(
            u=float(np.clip(centre[0] / width, 0, 1)),
            v=float(np.clip(centre[1] / height, 0, 1)),
            size=float(np.sqrt(area / (width * height))),
            tilt_x=float(np.log((left + eps) / (right + eps))),
            tilt_y=float(np.log((top + eps) / (bottom + eps))),
        )

    @property
    def tilt(self) -> float:
        return float(np.hypot(self.tilt_x, self.tilt_y))

    def vector(self) -> np.ndarray:
        return np.array([self.u, self.v, self.size, self.tilt_x, self.tilt_y])

    def to_dict(self) -> dict[str, float]:
        return {k: round(getattr(self, k), 4) for k in ("u", "v", "size", "tilt_x", "tilt_y")}


def bbox(outline: np.ndarray) -> list[float]:
    """[x0, y0, x1, y1] of the board outline, in pixels."""
    x0, y0 = outline.min(axis=0)
    x1, y1 = outline.max(axis=0)
    return [round(float(x0), 1), round(float(y0), 1), round(float(x1), 1), round(float(y1), 1)]


# -------------------------------------------------------------------------------------------- coverage
_ROW_NAMES = ("top", "middle", "bottom")
_COLUMN_NAMES = ("left", "centre", "right")


class CoverageTracker:
    """Judges a calibration run's frame sets, one run at a time (the plan's ``acceptor()``).

    ``accept(step, framesets)`` searches every 8-bit image stream for the board, writes
    ``calibration = {found, corners_px_bbox}`` into each frame's metadata (plus ``coverage`` when the
    frame set is accepted), and says whether to keep it, with an ``info`` dict: ``reason`` (human
    text for the events), ``device`` (the camera to blame when nothing is accepted in time) and, once
    accepted, ``coverage``.
    """

    def __init__(self, plan: Any):
        self.plan = plan
        self.retry_period_s = 1.0 / plan.rate_hz  # the FrameAcceptor interface (plan_kinds)
        self.timeout_s = plan.timeout_s
        self.board = plan.board
        self.spec = plan.coverage
        self.columns, self.rows = self.spec.grid
        self.size_classes = len(self.spec.size_edges) + 1
        self.tilt_classes = len(self.spec.tilt_edges) + 1
        self.cells_total = self.columns * self.rows * self.size_classes * self.tilt_classes
        self.covered: set[tuple[int, int, int, int]] = set()
        self.accepted: list[ViewFeatures] = []
        self._step: int | None = None
        self._step_began = 0.0
        self._tries = 0
        self._misses: dict[str, int] = {}  # per "camera/stream": tries without the board
        self._repeats = 0
        self.detect_s: list[float] = []

    # -- the hook -------------------------------------------------------------------------------
    def accept(self, step: Any, framesets: list[Any]) -> tuple[bool, dict[str, Any]]:
        """Find the board in every image, then judge the view: a repeat, a covered cell, or kept."""
        if step.index != self._step:
            self._step, self._step_began, self._tries, self._misses, self._repeats = (
                step.index,
                time.monotonic(),
                0,
                {},
                0,
            )
        self._tries += 1
        reference, missing, searched = self._find_boards(framesets)
        if not searched:
            camera = framesets[0].camera if framesets else "?"
            return False, {
                "device": camera,
                "reason": f"no 8-bit image stream to look for the board in "
                f"({', '.join(fs.camera for fs in framesets)})",
            }
        if missing:
            return False, self._missing(missing)
        return self._judge_view(ViewFeatures.of(*reference), framesets)

    def _find_boards(
        self, framesets: list[Any]
    ) -> tuple[tuple[np.ndarray, int, int] | None, list[tuple[str, str]], int]:
        """Look for the board in every 8-bit image stream, noting the result in each frame's metadata.
        Returns the first outline found (with its image size), the (camera, stream) pairs without
        the board, and how many images were searched."""
        reference: tuple[np.ndarray, int, int] | None = None
        missing: list[tuple[str, str]] = []
        searched = 0
        for fs in framesets:
            for stream, frame in fs.frames.items():
                if stream in _NON_IMAGE_STREAMS or frame.image.dtype != np.uint8:
                    continue
                searched += 1
                t = time.perf_counter()
                outline = find_board(frame.image, self.board, self.plan.detect_max_px)
                self.detect_s.append(time.perf_counter() - t)
                frame.extra["calibration"] = {
                    "found": outline is not None,
                    "corners_px_bbox": None if outline is None else bbox(outline),
                }
                if outline is None:
                    missing.append((fs.camera, stream))
                elif reference is None:
                    reference = (outline, frame.image.shape[1], frame.image.shape[0])
        return reference, missing, searched

    def _missing(self, missing: list[tuple[str, str]]) -> dict[str, Any]:
        """The refusal when the board is not in every image: blames the camera that misses it most."""
        for camera, stream in missing:
            self._misses[f"{camera}/{stream}"] = self._misses.get(f"{camera}/{stream}", 0) + 1
        tally = sorted(self._misses.items(), key=lambda kv: -kv[1])
        return {
            "device": tally[0][0].split("/")[0],
            "reason": f"board not found in {', '.join(f'{c}/{s}' for c, s in missing)} "
            f"(of {self._tries} tries, missing in "
            f"{', '.join(f'{k} {n}' for k, n in tally)})",
            "missing": [f"{c}/{s}" for c, s in missing],
        }

    def _judge_view(self, features: ViewFeatures, framesets: list[Any]) -> tuple[bool, dict[str, Any]]:
        """The board is in every image: refuse a repeat or (until patience runs out) a covered cell."""
        cell = self.cell_of(features)
        nearest, distance = self._nearest(features)
        device = framesets[0].camera
        if nearest is not None and distance < self.spec.min_distance:
            self._repeats += 1
            return False, {
                "device": device,
                "reason": f"board found but it repeats accepted view {nearest + 1} "
                f"(distance {distance:.3f} < {self.spec.min_distance}; "
                f"{self._repeats} repeats); move or tilt it",
                "cell": self._cell_dict(cell),
            }
        new_cell = cell not in self.covered
        waited = time.monotonic() - self._step_began
        if not new_cell and len(self.covered) < self.cells_total and waited < self.spec.patience_s:
            return False, {
                "device": device,
                "reason": f"cell {self._cell_name(cell)} is covered; {self.hint()}",
                "cell": self._cell_dict(cell),
            }
        self.covered.add(cell)
        self.accepted.append(features)
        coverage = self.coverage(cell, new_cell, features)
        for fs in framesets:
            for frame in fs.frames.values():
                if "calibration" in frame.extra:
                    frame.extra["calibration"]["coverage"] = coverage
        return True, {
            "coverage": coverage,
            "reason": f"view {len(self.accepted)}/{self.plan.views} accepted "
            f"({self._cell_name(cell)}{', new cell' if new_cell else ''}); "
            f"{len(self.covered)} of {self.cells_total} cells covered",
        }

    # -- bookkeeping ----------------------------------------------------------------------------
    def cell_of(self, f: ViewFeatures) -> tuple[int, int, int, int]:
        return (
            min(int(f.u * self.columns), self.columns - 1),
            min(int(f.v * self.rows), self.rows - 1),
            bisect.bisect(self.spec.size_edges, f.size),
            bisect.bisect(self.spec.tilt_edges, f.tilt),
        )

    def _nearest(self, f: ViewFeatures) -> tuple[int | None, float]:
        if not self.accepted:
            return None, float("inf")
        distances = np.linalg.norm(np.array([a.vector() for a in self.accepted]) - f.vector(), axis=1)
        k = int(np.argmin(distances))
        return k, float(distances[k])

    def _position_name(self, column: int, row: int) -> str:
        if (self.columns, self.rows) == (3, 3):
            return "centre" if (column, row) == (1, 1) else f"{_ROW_NAMES[row]}-{_COLUMN_NAMES[column]}"
        return f"column {column + 1} row {row + 1}"

    def _cell_name(self, cell: tuple[int, int, int, int]) -> str:
        return (
            f"{self._position_name(cell[0], cell[1])}, size {cell[2] + 1}/{self.size_classes}, "
            f"tilt {cell[3] + 1}/{self.tilt_classes}"
        )

    @staticmethod
    def _cell_dict(cell: tuple[int, int, int, int]) -> dict[str, int]:
        return dict(zip(("column", "row", "size", "tilt"), cell, strict=True))

    def _marginals(self) -> tuple[list[list[int]], list[int], list[int]]:
        positions = [[0] * self.columns for _ in range(self.rows)]
        sizes, tilts = [0] * self.size_classes, [0] * self.tilt_classes
        for f in self.accepted:
            column, row, size, tilt = self.cell_of(f)
            positions[row][column] += 1
            sizes[size] += 1
            tilts[tilt] += 1
        return positions, sizes, tilts

    def hint(self) -> str:
        """What to show next: board positions, sizes and tilts no accepted view has yet."""
        positions, sizes, tilts = self._marginals()
        wanted = [
            self._position_name(c, r)
            for r in range(self.rows)
            for c in range(self.columns)
            if not positions[r][c]
        ]
        if 0 in sizes:
            wanted.append("nearer" if sizes.index(0) > 0 else "further away")
        if 0 in tilts[1:]:
            wanted.append("tilted more")
        if not wanted:
            return "show it at a new position, distance or tilt"
        return "still wanted: " + ", ".join(wanted[:5]) + (" ..." if len(wanted) > 5 else "")

    def coverage(
        self,
        cell: tuple[int, int, int, int] | None = None,
        new_cell: bool = False,
        features: ViewFeatures | None = None,
    ) -> dict[str, Any]:
        """Coverage so far (goes into the accepted frames' metadata and the step event)."""
        positions, sizes, tilts = self._marginals()
        out: dict[str, Any] = {
            "views": len(self.accepted),
            "views_wanted": self.plan.views,
            "cells_covered": len(self.covered),
            "cells_total": self.cells_total,
            "positions": positions,
            "sizes": sizes,
            "tilts": tilts,
            "hint": self.hint(),
        }
        if cell is not None:
            out["cell"] = self._cell_dict(cell)
            out["new_cell"] = new_cell
        if features is not None:
            out["view"] = features.to_dict()
        return out
