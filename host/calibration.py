"""Camera and stereo-pair calibration from chessboard or ChArUco views (Zhang's method, OpenCV 5).

Pipeline: detect the board in every view (chessboard corners refined to sub-pixel accuracy, or
ChArUco corners interpolated from the ArUco markers), reject views where the board is not found,
calibrate, reject views whose reprojection error is a gross outlier (above both 3x the median view
error and the median plus 4 robust standard deviations), calibrate again on the kept views. A stereo
pair is calibrated camera by camera first, then the extrinsics are estimated with the intrinsics
held fixed, outlier pairs are dropped the same way, and the pair is rectified.

Calibration JSON (``save_calibration`` / ``load_calibration``); lengths are in metres, angles as
rotation matrices, matrices as nested row lists, reprojection errors in pixels:

Single camera, ``"schema": "phenorig.camera_calibration/1"``::

    board            {"kind": "chessboard"|"charuco", "columns", "rows", "square_m",
                      "marker_m", "dictionary"}  (chessboard: inner corners; ChArUco: squares)
    image_size       [width, height] in pixels
    K                3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    dist             OpenCV distortion coefficients [k1, k2, p1, p2, k3, ...]
    rms_px           overall RMS reprojection error over the kept views
    per_view_rms_px  {view name: RMS error} for the kept views (final calibration)
    rejected_views   {view name: reason} (board not found / outlier error)
    views_used       number of kept views

Stereo pair, ``"schema": "phenorig.stereo_calibration/1"``: ``board``, ``image_size`` as above, plus::

    left, right      the single-camera records above (K, dist, rms_px, per_view_rms_px, ...)
    R, T             rotation (3x3) and translation (3, metres) taking left-camera coordinates to
                     right-camera coordinates: x_right = R x_left + T
    E, F             essential and fundamental matrices
    R1, R2           rectifying rotations of the left and right cameras (3x3)
    P1, P2           3x4 projection matrices in the rectified frames (P2[0][3] = fx' * Tx')
    Q                4x4 disparity-to-depth matrix of the rectified left camera (metres)
    roi_left, roi_right  [x, y, w, h] of the all-valid region of each rectified image
    rectify_alpha    the free-scaling parameter used by stereoRectify (0 = only valid pixels)
    baseline_m       |T|
    rms_px           overall stereo RMS reprojection error (both cameras, kept pairs)
    per_view_rms_px  {pair name: [left RMS, right RMS]}
    rejected_views   {pair name: reason}
    views_used       number of kept pairs

Rectification maps are not stored (they are large and cheap to rebuild): ``rectification_maps``
recomputes them from K, dist, R1/R2 and P1/P2.
"""

from __future__ import annotations

import argparse
import glob
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError, StorageError
from host.stage import stage

log = structlog.get_logger()

CAMERA_SCHEMA = "phenorig.camera_calibration/1"
STEREO_SCHEMA = "phenorig.stereo_calibration/1"
_MIN_VIEWS = 3
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration target. Chessboard: ``columns`` x ``rows`` inner corners. ChArUco: squares."""

    kind: str = "chessboard"
    columns: int = 9
    rows: int = 6
    square_m: float = 0.025
    marker_m: float | None = None
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self):
        if self.kind not in ("chessboard", "charuco"):
            raise ValueError(f"board kind must be 'chessboard' or 'charuco', got {self.kind!r}")
        if self.columns < 2 or self.rows < 2 or self.square_m <= 0:
            raise ValueError("board needs at least 2x2 corners/squares and a positive square size")
        if self.kind == "charuco":
            if self.marker_m is None or not 0 < self.marker_m < self.square_m:
                raise ValueError("ChArUco board needs 0 < marker_m < square_m")
            if not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")

    def chessboard_object_points(self) -> np.ndarray:
        grid = np.mgrid[0 : self.columns, 0 : self.rows].T.reshape(-1, 2)
        points = np.zeros((len(grid), 3), np.float32)
        points[:, :2] = grid * self.square_m
        return points

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.columns, self.rows), self.square_m, self.marker_m, dictionary)

    @classmethod
    def from_dict(cls, data: dict) -> BoardSpec:
        return cls(
            **{
                k: data[k]
                for k in ("kind", "columns", "rows", "square_m", "marker_m", "dictionary")
                if k in data
            }
        )


@dataclass
class BoardView:
    """The board seen in one image: matching 3D board points, 2D image points and corner ids."""

    object_points: np.ndarray  # (N, 3) float32, metres in the board frame
    image_points: np.ndarray  # (N, 2) float32, pixels
    ids: np.ndarray  # (N,) int, corner index on the board


# --------------------------------------------------------------------------------------------- detect
def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def find_chessboard_corners(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Inner corners (N, 2) of a ``pattern`` = (columns, rows) chessboard, refined to sub-pixel
    accuracy, or None when the whole board is not found."""
    gray = _gray(image)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    corners = corners.reshape(-1, 2)
    # the refinement window must not reach the neighbouring corners: a window as large as OpenCV's
    # usual 11 px half-size on small boards pulls corners and doubles the RMS (0.41 -> 0.18 px here)
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(
        np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
        np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
    )
    half = int(np.clip(spacing * 0.3, 2, 11))
    refined = cv2.cornerSubPix(
        gray, corners.reshape(-1, 1, 2).astype(np.float32), (half, half), (-1, -1), _SUBPIX_CRITERIA
    )
    return refined.reshape(-1, 2)


def find_charuco_corners(image: np.ndarray, spec: BoardSpec, min_corners: int = 6) -> BoardView | None:
    """ChArUco corners interpolated from the detected markers (sub-pixel refined by OpenCV)."""
    board = spec.charuco_board()
    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(_gray(image))
    if ids is None or len(ids) < min_corners:
        return None
    object_points, image_points = board.matchImagePoints(corners, ids)
    if object_points is None or len(object_points) < min_corners:
        return None
    return BoardView(
        object_points.reshape(-1, 3).astype(np.float32),
        image_points.reshape(-1, 2).astype(np.float32),
        ids.reshape(-1).astype(int),
    )


def detect_board(image: np.ndarray, spec: BoardSpec) -> BoardView | None:
    if spec.kind == "charuco":
        return find_charuco_corners(image, spec)
    corners = find_chessboard_corners(image, (spec.columns, spec.rows))
    if corners is None:
        return None
    object_points = spec.chessboard_object_points()
    return BoardView(object_points, corners.astype(np.float32), np.arange(len(object_points)))


# ---------------------------------------------------------------------------------------- calibrate
def _outlier_views(errors: dict[str, float]) -> list[str]:
    """Views whose error is a gross outlier: above 3x the median and median + 4 robust sigmas."""
    values = np.array(list(errors.values()))
    median = float(np.median(values))
    sigma = 1.4826 * float(np.median(np.abs(values - median)))
    limit = max(3.0 * median, median + 4.0 * sigma)
    return [name for name, error in errors.items() if error > limit]


def _calibrate_views(views: dict[str, BoardView], image_size: tuple[int, int], flags: int):
    names = list(views)
    result = cv2.calibrateCameraExtended(
        [views[n].object_points for n in names],
        [views[n].image_points for n in names],
        image_size,
        None,
        None,
        flags=flags,
    )
    rms, camera_matrix, dist = result[0], result[1], result[2]
    per_view = {n: float(e) for n, e in zip(names, np.asarray(result[7]).reshape(-1), strict=True)}
    return float(rms), camera_matrix, dist.reshape(-1), per_view


def _load_images(images: Iterable[tuple[str, np.ndarray | str | Path]]):
    for name, image in images:
        if isinstance(image, (str, Path)):
            loaded = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
            if loaded is None:
                raise StorageError(f"cannot read calibration image {image}")
            image = loaded
        yield name, image


def calibrate_camera(
    images: Iterable[tuple[str, np.ndarray | str | Path]],
    spec: BoardSpec,
    flags: int = 0,
    *,
    progress: bool = True,
) -> dict:
    """Calibrate one camera from (name, image or path) views; returns the camera-calibration record."""
    views: dict[str, BoardView] = {}
    rejected: dict[str, str] = {}
    image_size = None
    for name, image in tqdm(list(_load_images(images)), desc="detect board", disable=not progress):
        size = (image.shape[1], image.shape[0])
        if image_size is None:
            image_size = size
        elif size != image_size:
            raise ReconstructionError(f"calibration: view {name} is {size}, others are {image_size}")
        view = detect_board(image, spec)
        if view is None:
            rejected[name] = "board not found"
        else:
            views[name] = view
    return _calibrate_detected(views, rejected, image_size, spec, flags)


def _calibrate_detected(views, rejected, image_size, spec: BoardSpec, flags: int) -> dict:
    if len(views) < _MIN_VIEWS:
        raise ReconstructionError(
            f"calibration: board found in {len(views)} views, need at least {_MIN_VIEWS} ({rejected})"
        )
    rms, camera_matrix, dist, per_view = _calibrate_views(views, image_size, flags)
    outliers = _outlier_views(per_view)
    if outliers and len(views) - len(outliers) >= _MIN_VIEWS:
        for name in outliers:
            rejected[name] = f"outlier reprojection error {per_view[name]:.3f} px"
            del views[name]
        rms, camera_matrix, dist, per_view = _calibrate_views(views, image_size, flags)
    log.info(
        "camera calibrated",
        views=len(views),
        rejected=len(rejected),
        rms_px=round(rms, 4),
        fx=round(float(camera_matrix[0, 0]), 2),
        fy=round(float(camera_matrix[1, 1]), 2),
    )
    return {
        "schema": CAMERA_SCHEMA,
        "board": asdict(spec),
        "image_size": list(image_size),
        "K": camera_matrix.tolist(),
        "dist": dist.tolist(),
        "rms_px": rms,
        "per_view_rms_px": per_view,
        "rejected_views": rejected,
        "views_used": len(views),
        "_views": views,  # detections, for the stereo step; dropped on save
    }


def _common_corners(left: BoardView, right: BoardView) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    common, left_index, right_index = np.intersect1d(left.ids, right.ids, return_indices=True)
    if len(common) < 6:
        return None
    return left.object_points[left_index], left.image_points[left_index], right.image_points[right_index]


def calibrate_stereo(
    pairs: Sequence[tuple[str, np.ndarray | str | Path, np.ndarray | str | Path]],
    spec: BoardSpec,
    flags: int = 0,
    rectify_alpha: float = 0.0,
    *,
    progress: bool = True,
) -> dict:
    """Calibrate a stereo pair from (name, left, right) views; returns the stereo-calibration record."""
    with stage("calibration/left"):
        left = calibrate_camera([(n, a) for n, a, _ in pairs], spec, flags, progress=progress)
    with stage("calibration/right"):
        right = calibrate_camera([(n, b) for n, _, b in pairs], spec, flags, progress=progress)
    if left["image_size"] != right["image_size"]:
        raise ReconstructionError(
            f"stereo calibration: left images are {left['image_size']}, right {right['image_size']}"
        )
    image_size = tuple(left["image_size"])
    matched, rejected = _stereo_views(pairs, left, right)
    with stage("calibration/stereo"):
        names, result, per_view = _solve_without_outliers(matched, rejected, left, right, image_size)
    rms, rotation, translation, essential, fundamental = (
        float(result[0]),
        result[5],
        result[6].reshape(3),
        result[7],
        result[8],
    )
    r1, r2, p1, p2, q, roi1, roi2 = cv2.stereoRectify(
        np.array(left["K"]),
        np.array(left["dist"]),
        np.array(right["K"]),
        np.array(right["dist"]),
        image_size,
        rotation,
        translation.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=rectify_alpha,
    )
    baseline = float(np.linalg.norm(translation))
    log.info(
        "stereo calibrated",
        pairs=len(names),
        rejected=len(rejected),
        rms_px=round(rms, 4),
        baseline_mm=round(baseline * 1000, 2),
    )
    for camera in (left, right):
        camera.pop("_views", None)
    return {
        "schema": STEREO_SCHEMA,
        "board": asdict(spec),
        "image_size": list(image_size),
        "left": left,
        "right": right,
        "R": rotation.tolist(),
        "T": translation.tolist(),
        "E": essential.tolist(),
        "F": fundamental.tolist(),
        "R1": r1.tolist(),
        "R2": r2.tolist(),
        "P1": p1.tolist(),
        "P2": p2.tolist(),
        "Q": q.tolist(),
        "roi_left": [int(v) for v in roi1],
        "roi_right": [int(v) for v in roi2],
        "rectify_alpha": rectify_alpha,
        "baseline_m": baseline,
        "rms_px": rms,
        "per_view_rms_px": per_view,
        "rejected_views": rejected,
        "views_used": len(names),
    }


def _stereo_views(pairs: Sequence[tuple], left: dict, right: dict) -> tuple[dict[str, tuple], dict[str, str]]:
    """The views both cameras accepted, with their common corners, and why the others were rejected."""
    rejected: dict[str, str] = {}
    matched: dict[str, tuple] = {}
    for name, _, _ in pairs:
        reasons = [
            f"{side}: {cal['rejected_views'][name]}"
            for side, cal in (("left", left), ("right", right))
            if name in cal["rejected_views"]
        ]
        if reasons:
            rejected[name] = "; ".join(reasons)
            continue
        common = _common_corners(left["_views"][name], right["_views"][name])
        if common is None:
            rejected[name] = "fewer than 6 corners seen by both cameras"
        else:
            matched[name] = common
    if len(matched) < _MIN_VIEWS:
        raise ReconstructionError(f"stereo calibration: only {len(matched)} usable pairs ({rejected})")
    return matched, rejected


def _solve_without_outliers(
    matched: dict[str, tuple], rejected: dict[str, str], left: dict, right: dict, image_size: tuple
) -> tuple[list[str], tuple, dict[str, list[float]]]:
    """The extrinsics (intrinsics fixed), solved again without the views whose stereo reprojection
    error is an outlier (they are added to ``rejected``). Returns (names used, OpenCV's result,
    per-view RMS)."""
    k1, d1 = np.array(left["K"]), np.array(left["dist"])
    k2, d2 = np.array(right["K"]), np.array(right["dist"])

    def solve(names):
        result = cv2.stereoCalibrateExtended(
            [matched[n][0] for n in names],
            [matched[n][1] for n in names],
            [matched[n][2] for n in names],
            k1,
            d1,
            k2,
            d2,
            image_size,
            None,
            None,
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6),
        )
        errors = np.asarray(result[11]).reshape(len(names), 2)
        return result, {n: [float(e[0]), float(e[1])] for n, e in zip(names, errors, strict=True)}

    names = list(matched)
    result, per_view = solve(names)
    outliers = _outlier_views({n: float(np.hypot(*e) / np.sqrt(2)) for n, e in per_view.items()})
    if outliers and len(names) - len(outliers) >= _MIN_VIEWS:
        for name in outliers:
            rejected[name] = f"outlier stereo reprojection error {per_view[name]}"
        names = [n for n in names if n not in outliers]
        result, per_view = solve(names)
    return names, result, per_view


# ------------------------------------------------------------------------------------ use and store
def rectification_maps(calibration: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(left_x, left_y, right_x, right_y) float32 maps for cv2.remap into the rectified pair."""
    size = tuple(calibration["image_size"])
    maps = []
    for side, rect, proj in (("left", "R1", "P1"), ("right", "R2", "P2")):
        camera = calibration[side]
        map_x, map_y = cv2.initUndistortRectifyMap(
            np.array(camera["K"]),
            np.array(camera["dist"]),
            np.array(calibration[rect]),
            np.array(calibration[proj]),
            size,
            cv2.CV_32FC1,
        )
        maps += [map_x, map_y]
    return tuple(maps)


def _without_private(record: dict) -> dict:
    clean = {}
    for key, value in record.items():
        if key.startswith("_"):
            continue
        clean[key] = _without_private(value) if isinstance(value, dict) else value
    return clean


def save_calibration(calibration: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_without_private(calibration), indent=2))
    return path


_REQUIRED = {
    CAMERA_SCHEMA: ("image_size", "K", "dist"),
    STEREO_SCHEMA: ("image_size", "left", "right", "R", "T", "R1", "R2", "P1", "P2", "Q", "baseline_m"),
}


def load_calibration(path: str | Path) -> dict:
    """Read and check a calibration JSON written by ``save_calibration``."""
    from host.files.schemas import load_json

    path = Path(path)
    data = load_json(path)  # strict: NaN/Infinity and duplicate keys refused
    schema = data.get("schema") if isinstance(data, dict) else None
    if schema not in _REQUIRED:
        raise StorageError(f"{path}: 'schema' must be one of {sorted(_REQUIRED)}, got {schema!r}")
    missing = [key for key in _REQUIRED[schema] if key not in data]
    if schema == STEREO_SCHEMA:
        missing += [
            f"{side}.{key}"
            for side in ("left", "right")
            for key in ("K", "dist")
            if key not in data.get(side, {})
        ]
    if missing:
        raise StorageError(f"{path}: calibration lacks {', '.join(missing)}")
    if schema == STEREO_SCHEMA:  # types and sizes of every field (docs/schemas/)
        from host.files.schemas import validate

        validate(data, "stereo_calibration", str(path))
    return data


# ------------------------------------------------------------------------------------------------ CLI
def _paths(pattern: str) -> list[Path]:
    paths = sorted(Path(p) for p in glob.glob(pattern))
    if not paths:
        raise StorageError(f"no images match {pattern!r}")
    return paths


def main_calibrate(argv: list[str]) -> int:
    """``python -m host calibrate``: mono (``--images``) or stereo (``--left`` + ``--right``)."""
    from host.cli_types import bounded_int, finite_float

    parser = argparse.ArgumentParser(prog="python -m host calibrate", description=__doc__.split("\n")[0])
    parser.add_argument("--images", help="glob of single-camera views, e.g. 'cal/left*.jpg'")
    parser.add_argument("--left", help="glob of left views (stereo); paired with --right in sorted order")
    parser.add_argument("--right", help="glob of right views (stereo)")
    parser.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard")
    parser.add_argument(
        "--columns", type=bounded_int(2, 200), default=9, help="chessboard inner corners / ChArUco squares"
    )
    parser.add_argument("--rows", type=bounded_int(2, 200), default=6)
    parser.add_argument("--square-mm", type=finite_float(0.0, 10000.0, low_open=True), default=25.0)
    parser.add_argument(
        "--marker-mm",
        type=finite_float(0.0, 10000.0, low_open=True),
        default=None,
        help="ChArUco marker side",
    )
    parser.add_argument("--dictionary", default="DICT_5X5_100")
    parser.add_argument("--rational", action="store_true", help="8-coefficient rational distortion model")
    parser.add_argument(
        "--alpha", type=finite_float(0.0, 1.0), default=0.0, help="stereoRectify free scaling (0..1)"
    )
    parser.add_argument("--out", required=True, help="calibration JSON to write (a PNG is written beside it)")
    args = parser.parse_args(argv)
    spec = BoardSpec(
        args.board,
        args.columns,
        args.rows,
        args.square_mm / 1000.0,
        None if args.marker_mm is None else args.marker_mm / 1000.0,
        args.dictionary,
    )
    flags = cv2.CALIB_RATIONAL_MODEL if args.rational else 0
    from host.pictures import save_calibration_picture

    if args.images:
        calibration = calibrate_camera([(p.stem, p) for p in _paths(args.images)], spec, flags)
        sample = None
    elif args.left and args.right:
        left, right = _paths(args.left), _paths(args.right)
        if len(left) != len(right):
            raise StorageError(f"{len(left)} left images but {len(right)} right images")
        names = [f"{a.stem}|{b.stem}" for a, b in zip(left, right, strict=True)]
        calibration = calibrate_stereo(list(zip(names, left, right, strict=True)), spec, flags, args.alpha)
        sample = (cv2.imread(str(left[0])), cv2.imread(str(right[0])))
    else:
        parser.error("give --images, or --left and --right")
    out = save_calibration(calibration, args.out)
    save_calibration_picture(calibration, out.with_suffix(".png"), sample)
    print(
        f"rms {calibration['rms_px']:.4f} px over {calibration['views_used']} views"
        + (f", baseline {calibration['baseline_m'] * 1000:.2f} mm" if "baseline_m" in calibration else "")
    )
    for name, error in calibration["per_view_rms_px"].items():
        print(f"  {name}: {error}")
    for name, reason in calibration["rejected_views"].items():
        print(f"  rejected {name}: {reason}")
    print(f"wrote {out}")
    return 0
