"""The belt: its plane in the camera frame, the belt frame, heights above it, and its motion.

Belt frame: origin on the belt plane below the camera centre, z = the plane normal towards the camera,
x = the direction the belt moves (estimated from the tubers' motion), y = z x x. Heights and tuber points
are in this frame, in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.errors import ReconstructionError
from host.cloud import fit_plane_ransac
from host.conveyor.frames import Intrinsics, RGBDFrame


@dataclass
class BeltPlane:
    normal: np.ndarray  # unit, camera frame, pointing from the belt towards the camera
    d: float  # normal . p + d = height of camera-frame point p above the belt (m)
    rms_m: float
    inlier_fraction: float
    x_axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # camera frame

    def set_motion_direction(self, direction_cam: np.ndarray) -> None:
        x = np.asarray(direction_cam, float)
        x = x - (x @ self.normal) * self.normal
        if np.linalg.norm(x) < 1e-9:
            raise ReconstructionError("belt motion is along the camera axis: not a belt seen from above")
        self.x_axis = x / np.linalg.norm(x)

    def cam_to_belt(self) -> np.ndarray:
        """4x4 camera -> belt frame."""
        z = self.normal
        x = self.x_axis - (self.x_axis @ z) * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rot = np.stack([x, y, z])
        origin = -self.d * z  # the foot of the camera centre on the plane (camera frame)
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = -rot @ origin
        return out

    def height_map(self, depth_mm: np.ndarray, intr: Intrinsics, rays=None) -> np.ndarray:
        """Height above the belt per pixel (m, float32); NaN where depth is missing."""
        xs, ys = rays if rays is not None else intr.rays()
        z = depth_mm.astype(np.float32) * np.float32(0.001)
        n = self.normal.astype(np.float32)
        along = n[0] * xs[None, :] + n[1] * ys[:, None] + n[2]
        h = z * along + np.float32(self.d)
        h[depth_mm == 0] = np.nan
        return h


def backproject(
    depth_mm: np.ndarray, intr: Intrinsics, mask: np.ndarray, rays=None
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (m) of the masked pixels with depth, and their flat pixel indices."""
    xs, ys = rays if rays is not None else intr.rays()
    idx = np.flatnonzero(mask.ravel() & (depth_mm.ravel() > 0))
    rows, cols = np.divmod(idx, depth_mm.shape[1])
    z = depth_mm.ravel()[idx].astype(np.float64) * 0.001
    return np.stack([xs[cols] * z, ys[rows] * z, z], axis=1), idx


def fit_belt(frames: list[RGBDFrame], threshold_m: float = 0.003, step: int = 6, seed: int = 0) -> BeltPlane:
    """The belt plane from a few frames: the plane with the most points, the tubers on its camera side."""
    pts = []
    for f in frames:
        grid = np.zeros(f.depth_mm.shape, bool)
        grid[::step, ::step] = True
        p, _ = backproject(f.depth_mm, f.intrinsics, grid)
        pts.append(p)
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(points) < 500:
        raise ReconstructionError(f"belt plane: only {len(points)} depth samples; is the depth stream empty?")
    normal, d, inliers = fit_plane_ransac(points, threshold_m, iterations=300, seed=seed)
    if normal[2] > 0:  # point from the belt towards the camera (the camera looks along +z)
        normal, d = -normal, -d
    # the tubers lie on the camera side: the inliers must be the farthest big surface
    above = points @ normal + d
    if np.mean(above < -4 * threshold_m) > 0.05:
        raise ReconstructionError(
            f"belt plane: {np.mean(above < -4 * threshold_m):.0%} of the points lie beyond it; the largest "
            "plane seen is not the belt"
        )
    residual = above[inliers]
    return BeltPlane(normal, float(d), float(np.sqrt(np.mean(residual**2))), float(inliers.mean()))
