"""Validation helpers of the stem pipeline, used by the benches and tests only (moved out of host.stems,
which still re-exports them lazily): synthetic stereo scans of a cylinder with known diameter and the
simulated stems scene rendered as a rectified pair."""

from __future__ import annotations

import cv2
import numpy as np


def _ray_cylinder(
    rays: np.ndarray, point: np.ndarray, direction: np.ndarray, radius: float, along: tuple[float, float]
) -> np.ndarray:
    """Distance t along unit rays from the origin to the first hit of a finite cylinder (inf = miss)."""
    w = -point
    ray_perp = rays - np.outer(rays @ direction, direction)
    w_perp = w - (w @ direction) * direction
    a = np.einsum("ij,ij->i", ray_perp, ray_perp)
    b = 2 * ray_perp @ w_perp
    c = w_perp @ w_perp - radius**2
    disc = b**2 - 4 * a * c
    t = np.full(len(rays), np.inf)
    hit = disc >= 0
    t_hit = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    s = (t_hit[:, None] * rays[hit] - point) @ direction
    t_hit[(s < along[0]) | (s > along[1]) | (t_hit <= 0)] = np.inf
    t[hit] = t_hit
    return t


def _leaf_blade(
    rng: np.random.Generator, base: np.ndarray, direction: np.ndarray, radius: float, step: float
) -> np.ndarray:
    """A flat elliptic blade leaving the stem towards the camera side, sampled at pixel density
    (``step``: one pixel's size at the stem)."""
    along = rng.uniform(0.04, 0.11)
    heading = rng.uniform(-2.4, -0.7)  # radians around the stem, -pi/2 = straight at the camera
    out = np.array([np.cos(heading), 0.0, np.sin(heading)])
    out -= (out @ direction) * direction
    out /= np.linalg.norm(out)
    elevation = np.radians(rng.uniform(10, 35))
    length_dir = np.cos(elevation) * out + np.sin(elevation) * direction
    width_dir = np.cross(length_dir, direction)
    width_dir /= np.linalg.norm(width_dir)
    half_length, half_width = rng.uniform(0.02, 0.035), rng.uniform(0.006, 0.01)
    a, b = np.meshgrid(np.arange(-1, 1, step / half_length), np.arange(-1, 1, step / half_width))
    inside = (a**2 + b**2) <= 1
    attach = base + along * direction + radius * out
    return (
        attach
        + ((a[inside] + 1) * half_length)[:, None] * length_dir
        + (b[inside] * half_width)[:, None] * width_dir
    )


def synthetic_stem_scan(
    diameter_m: float,
    rng: np.random.Generator,
    *,
    distance_m: float = 0.38,
    focal_px: float = 1000.0,
    baseline_m: float = 0.038,
    disparity_noise_px: float = 0.25,
    camera_height_m: float = 0.16,
    attachment: str | None = "random",
    tilt_max_deg: float = 5.0,
    outlier_fraction: float = 0.02,
) -> dict:
    """A stem as a stereo camera sees it: rays through a pixel grid hit a (tilted) cylinder, only the
    front half is seen, depth gets the stereo error sigma_z = z^2 / (f B) * sigma_d, and a leaf or a
    collar may sit in or near the measuring band. Camera frame (x right, y down, z forward); ground
    plane y = camera_height_m, i.e. n = (0, -1, 0), d = camera_height_m.

    Returns {points, ground_normal, ground_d, diameter_m, attachment, axis}."""
    radius = diameter_m / 2
    tilt = np.radians(rng.uniform(0, tilt_max_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    up = np.array([0.0, -1.0, 0.0])
    direction = np.array([np.sin(tilt) * np.cos(azimuth), -np.cos(tilt), np.sin(tilt) * np.sin(azimuth)])
    base = np.array([rng.uniform(-0.05, 0.05), camera_height_m, distance_m + rng.uniform(-0.02, 0.02)])
    # pixels covering the stem from 1 cm to 14 cm above the ground
    heights = np.array([0.01, 0.14])
    ends = base + heights[:, None] * direction / (direction @ up)
    u_range = focal_px * (
        np.array([ends[:, 0].min() - 2.5 * radius, ends[:, 0].max() + 2.5 * radius]) / distance_m
    )
    v_range = focal_px * np.sort(ends[:, 1]) / ends[:, 2].mean()
    us, vs = np.meshgrid(
        np.arange(np.floor(u_range[0]), np.ceil(u_range[1])),
        np.arange(np.floor(v_range[0]), np.ceil(v_range[1])),
    )
    rays = np.column_stack([us.ravel() / focal_px, vs.ravel() / focal_px, np.ones(us.size)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    t = _ray_cylinder(rays, base, direction, radius, (0.0, 0.2))
    kinds = np.zeros(len(rays), int)
    kind = attachment
    if attachment == "random":
        kind = rng.choice(["leaf", "collar", "none"], p=[0.4, 0.4, 0.2])
    if kind == "collar":
        collar_radius = radius + rng.uniform(0.003, 0.006)
        centre = rng.uniform(0.04, 0.11)
        height = rng.uniform(0.005, 0.009)
        t_collar = _ray_cylinder(
            rays, base, direction, collar_radius, (centre - height / 2, centre + height / 2)
        )
        closer = t_collar < t
        t[closer], kinds[closer] = t_collar[closer], 1
    points = rays[np.isfinite(t)] * t[np.isfinite(t), None]
    kinds = kinds[np.isfinite(t)]
    if kind == "leaf":
        leaf = _leaf_blade(rng, base, direction, radius, distance_m / focal_px)
        points = np.vstack([points, leaf])
        kinds = np.concatenate([kinds, np.full(len(leaf), 2)])
    # stereo depth error along each ray
    depth = points[:, 2]
    sigma = depth**2 / (focal_px * baseline_m) * disparity_noise_px
    points = points * ((depth + rng.normal(0, 1, len(depth)) * sigma) / depth)[:, None]
    outliers = int(outlier_fraction * len(points))
    if outliers:
        centre = points.mean(axis=0)
        noise = centre + rng.normal(0, 3 * radius + 0.005, (outliers, 3))
        points = np.vstack([points, noise])
        kinds = np.concatenate([kinds, np.full(outliers, 3)])
    return {
        "points": points,
        "kinds": kinds,
        "ground_normal": up,
        "ground_d": camera_height_m,
        "diameter_m": diameter_m,
        "attachment": kind,
        "axis": direction,
    }


def render_stems_pair(
    seed: int = 0,
    baseline_m: float = 0.038,
    noise_seeds: tuple[int, int] = (1, 2),
    size: tuple[int, int] | None = None,
    focal_px: float | None = None,
    scene_params: dict | None = None,
) -> dict:
    """A rectified left/right pair (BGR) of the simulated stems scene from its default viewpoint (its
    default 1280x720 camera unless ``size``/``focal_px`` are given), the right camera ``baseline_m`` to
    the right; with the intrinsics, pose and ground truth. ``scene_params`` go to ``make_scene``
    (e.g. ``{"varied": True}``)."""
    from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene

    scene = make_scene("stems", seed, **(scene_params or {}))
    camera, world_to_cam = default_camera_for("stems")
    if size is not None or focal_px is not None:
        width, height = size or (camera.width, camera.height)
        camera = PinholeCamera.from_fov(width, height, focal_px or camera.fx)
    right_to_cam = np.array(world_to_cam, dtype=float).copy()
    right_to_cam[0, 3] -= baseline_m  # x_right = x_left - B: same orientation, shifted along +x
    left = scene.render(camera, world_to_cam, outputs=("color",), noise_seed=noise_seeds[0]).color
    right = scene.render(camera, right_to_cam, outputs=("color",), noise_seed=noise_seeds[1]).color
    return {
        "left": cv2.cvtColor(np.asarray(left), cv2.COLOR_RGB2BGR),
        "right": cv2.cvtColor(np.asarray(right), cv2.COLOR_RGB2BGR),
        "intrinsics": camera.to_dict(),
        "world_to_cam": np.asarray(world_to_cam, float),
        "baseline_m": baseline_m,
        "truth": scene.ground_truth(),
    }


def stereo_of_pair(pair: dict, match_depth_range_m: tuple[float, float] = (0.25, 0.8)):
    """``host.stereo.reconstruct_pair`` on a ``render_stems_pair`` result (unfilled disparity)."""
    from host.stereo import reconstruct_pair

    intrinsics = pair["intrinsics"]
    return reconstruct_pair(
        pair["left"],
        pair["right"],
        focal_px=intrinsics["fx"],
        baseline_m=pair["baseline_m"],
        cx=intrinsics["cx"],
        cy=intrinsics["cy"],
        match_depth_range_m=match_depth_range_m,
        use_filled=False,
    )
