"""Calibrated geometry of the fusion: rectified stereo, the thermal camera, depth buffer and grid."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from host.thermal.images import excess_green


@dataclass
class FusionGeometry:
    """Everything geometric the fusion needs, in the rectified left camera frame.

    ``P1``/``P2``: rectified 3x4 projections; ``thermal_K``/``thermal_dist``; ``R``/``T``: rectified-left
    frame -> thermal frame; ``maps``: rectification maps (None for an already rectified pair).
    """

    image_size: tuple[int, int]
    P1: np.ndarray
    P2: np.ndarray
    baseline_m: float
    thermal_size: tuple[int, int]
    thermal_K: np.ndarray
    thermal_dist: np.ndarray
    R: np.ndarray
    T: np.ndarray
    stereo_calibration: dict | None = None

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @classmethod
    def from_calibrations(cls, stereo: dict, thermal: dict) -> FusionGeometry:
        """From a ``host.calibration`` stereo record (or a rectified description: ``rectified: true``,
        ``image_size``, ``fx``, ``cx``, ``cy``, ``baseline_m``) and a thermal record
        (``K``, ``dist``, ``image_size``, ``R``/``T`` = left camera frame -> thermal frame)."""
        size = tuple(int(v) for v in stereo["image_size"])
        if stereo.get("rectified"):
            fx, cx, cy = float(stereo["fx"]), float(stereo["cx"]), float(stereo["cy"])
            fy = float(stereo.get("fy", fx))
            baseline = float(stereo["baseline_m"])
            p1 = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]], float)
            p2 = p1.copy()
            p2[0, 3] = -fx * baseline
            rect_from_left = np.eye(3)
            calibration = None
        else:
            p1, p2 = np.array(stereo["P1"], float), np.array(stereo["P2"], float)
            baseline = float(stereo["baseline_m"])
            rect_from_left = np.array(stereo["R1"], float)
            calibration = stereo
        r_tl = np.array(thermal["R"], float).reshape(3, 3)
        t_tl = np.array(thermal["T"], float).reshape(3)
        # X_t = R_tl X_left = R_tl R1^T X_rect
        return cls(
            image_size=size,
            P1=p1,
            P2=p2,
            baseline_m=baseline,
            thermal_size=tuple(int(v) for v in thermal["image_size"]),
            thermal_K=np.array(thermal["K"], float).reshape(3, 3),
            thermal_dist=np.array(thermal.get("dist", [0, 0, 0, 0, 0]), float).reshape(-1),
            R=r_tl @ rect_from_left.T,
            T=t_tl,
            stereo_calibration=calibration,
        )

    def project_to_thermal(self, points_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rectified-left points -> (N, 2) thermal pixel coordinates (x, y)."""
        if len(points_rect) == 0:
            return np.zeros((0, 2))
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(
            np.asarray(points_rect, np.float64).reshape(-1, 1, 3),
            rvec,
            self.T.reshape(3, 1),
            self.thermal_K,
            self.thermal_dist,
        )
        return uv.reshape(-1, 2)

    def depth_in_thermal(self, points_rect: np.ndarray) -> np.ndarray:
        return (np.asarray(points_rect) @ self.R.T + self.T)[:, 2]


@dataclass
class DenseGrid:
    """Left-image grid (every ``step`` px) with where each grid pixel's surface projects in the thermal
    image (calibrated geometry), its canopy greenness and the canopy region used for the SSIM."""

    step: int
    map_x: np.ndarray  # float32 (gh, gw) thermal x, -1 where unknown
    map_y: np.ndarray
    green: np.ndarray
    region: np.ndarray


def _grid_points(disparity: np.ndarray, geometry: FusionGeometry, step: int):
    """Rectified-left 3D points of a disparity map sampled every ``step`` px: (rows, cols, (gh, gw, 3), valid)."""
    h, w = disparity.shape
    rows, cols = np.arange(step // 2, h, step), np.arange(step // 2, w, step)
    d = disparity[np.ix_(rows, cols)].astype(np.float64)
    valid = np.isfinite(d) & (d > 0.5)
    fx, fy = geometry.P1[0, 0], geometry.P1[1, 1]
    cx, cy = geometry.P1[0, 2], geometry.P1[1, 2]
    z = np.where(valid, geometry.focal_px * geometry.baseline_m / np.where(valid, d, 1.0), 0.0)
    cc, rr = np.meshgrid(cols, rows)
    return rows, cols, np.stack([(cc - cx) * z / fx, (rr - cy) * z / fy, z], axis=-1), valid


def thermal_depth_buffer(points_rect: np.ndarray, geometry: FusionGeometry) -> np.ndarray:
    """Nearest surface depth (thermal frame) per thermal pixel from a dense cloud, spread by a 3x3
    minimum so sparse splats leave no holes; inf where nothing lands. The thermal camera sits beside the
    colour camera, so a surface the left camera sees may be hidden behind a leaf in the thermal view."""
    tw, th = geometry.thermal_size
    zbuf = np.full((th, tw), np.inf, np.float32)
    if len(points_rect) == 0:
        return zbuf
    uv = np.rint(geometry.project_to_thermal(points_rect)).astype(np.int64)
    z = geometry.depth_in_thermal(points_rect).astype(np.float32)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < tw) & (uv[:, 1] >= 0) & (uv[:, 1] < th) & (z > 0)
    index, depth = uv[inside, 1] * tw + uv[inside, 0], z[inside]
    order = np.lexsort((depth, index))  # by pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = index[order][1:] != index[order][:-1]
    zbuf.ravel()[index[order][first]] = depth[order][first]
    return cv2.erode(zbuf, np.ones((3, 3), np.uint8))  # erode = local minimum


def visible_in_thermal(
    points_rect: np.ndarray, zbuf: np.ndarray, geometry: FusionGeometry, tolerance_m: float
) -> np.ndarray:
    if len(points_rect) == 0:
        return np.zeros(0, bool)
    th, tw = zbuf.shape
    uv = np.rint(geometry.project_to_thermal(points_rect)).astype(np.int64)
    z = geometry.depth_in_thermal(points_rect)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < tw) & (uv[:, 1] >= 0) & (uv[:, 1] < th)
    nearest = np.full(len(z), np.inf)
    nearest[inside] = zbuf[uv[inside, 1], uv[inside, 0]]
    return inside & (z <= nearest + tolerance_m)


def dense_grid(
    left_rect: np.ndarray,
    canopy: np.ndarray,
    disparity: np.ndarray,
    geometry: FusionGeometry,
    step: int,
    zbuf: np.ndarray | None = None,
    occlusion_tolerance_m: float = 0.02,
) -> DenseGrid:
    rows, cols, pts, valid = _grid_points(disparity, geometry, step)
    if zbuf is not None:  # surfaces hidden from the thermal camera would compare a leaf with soil
        visible = np.zeros_like(valid)
        visible[valid] = visible_in_thermal(pts[valid], zbuf, geometry, occlusion_tolerance_m)
        valid &= visible
    map_x = np.full(valid.shape, -1.0, np.float32)
    map_y = np.full(valid.shape, -1.0, np.float32)
    uv = geometry.project_to_thermal(pts[valid])
    map_x[valid], map_y[valid] = uv[:, 0], uv[:, 1]
    # greenness sampled at exactly the grid pixels (a light blur keeps pixel noise out of the SSIM)
    green = excess_green(cv2.GaussianBlur(left_rect, (0, 0), 0.5 * step))[np.ix_(rows, cols)]
    canopy_grid = canopy[np.ix_(rows, cols)].astype(np.uint8)
    region = (cv2.dilate(canopy_grid, np.ones((5, 5), np.uint8)) > 0) & valid
    return DenseGrid(step, map_x, map_y, green.astype(np.float32), region)
