"""Metric scale and the turntable frame for turntable runs that carry no camera pose.

With a calibrated camera pose the commanded table angles give metric camera centres (host.sfm aligns
to them). A rig without one still knows its table angles, and that is enough for everything but scale:

- ``turntable_rig_from_matches``: the camera's pose relative to the rotation axis (up to scale and a
  shift along the axis) from the verified two-view matches and the angle differences alone: every pair
  of views is the same camera turned about one axis by a known angle, so the essential matrices share
  three parameters, refined on the Sampson error of all matches;
- ``turntable_axis_from_centres``: the axis of a reconstructed sweep (the camera centres lie on a circle
  whose normal is the axis), a check on the above and a way to level any model of a sweep;
- ``scale_from_object_prior``: scale factors from an object of known size (the pot: diameter across x/y,
  height along z, measured as an axis-aligned box on the levelled sparse cloud);
- ``scale_from_markers``: scale from printed ArUco markers of known edge length, triangulated with the
  model's cameras (median over markers and views, with the spread).

All return the figure with a quality measure; problems that leave no trustworthy scale raise
``ReconstructionError`` naming "scale/...".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import structlog

from agent.errors import PlanError, ReconstructionError

__all__ = [
    "ScalePrior",
    "ScaleEstimate",
    "TurntableRig",
    "turntable_rig_from_matches",
    "turntable_axis_from_centres",
    "turntable_rig_from_poses",
    "refine_rig_by_silhouettes",
    "rig_from_params",
    "rig_params",
    "scale_from_object_prior",
    "scale_from_markers",
    "detect_markers",
    "triangulate_views",
    "parse_scale_prior",
]

log = structlog.get_logger()


@dataclass(frozen=True)
class ScalePrior:
    """What a run without a camera pose can take its scale from (metres)."""

    pot_diameter_m: float | None = None  # top (rim) diameter of the pot
    pot_height_m: float | None = None
    marker_length_m: float | None = None  # edge of the printed ArUco markers (black square)
    marker_dictionary: str = "DICT_4X4_50"

    @property
    def has_pot(self) -> bool:
        return bool(self.pot_diameter_m) and bool(self.pot_height_m)

    @property
    def has_markers(self) -> bool:
        return bool(self.marker_length_m)


def parse_scale_prior(text: str) -> ScalePrior:
    """``pot=0.12x0.10`` (diameter x height) and/or ``marker=0.03[:DICT_4X4_50]``, comma separated.
    Bad text raises ``PlanError`` (a ``ValueError``) saying what was expected."""
    values: dict = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, value = item.partition("=")
        try:
            if key == "pot":
                diameter, _, height = value.partition("x")
                values["pot_diameter_m"], values["pot_height_m"] = float(diameter), float(height)
            elif key == "marker":
                length, _, dictionary = value.partition(":")
                values["marker_length_m"] = float(length)
                if dictionary:
                    if not hasattr(cv2.aruco, dictionary):
                        raise ValueError(f"unknown ArUco dictionary {dictionary!r}")
                    values["marker_dictionary"] = dictionary
            else:
                raise ValueError("unknown key")
        except ValueError as exc:
            raise PlanError(
                f"scale prior {item!r}: expected pot=DIAMETERxHEIGHT (metres) or "
                f"marker=LENGTH[:DICT_4X4_50] ({exc})"
            ) from None
    positive = [v for k, v in values.items() if k.endswith("_m")]
    if any(not v > 0 for v in positive):
        raise PlanError(f"scale prior {text!r}: sizes must be positive metres")
    return ScalePrior(**values)


@dataclass
class ScaleEstimate:
    """``scale`` multiplies model units into metres; ``spread`` is its relative uncertainty figure
    (robust relative spread of the samples, or the disagreement of independent factors)."""

    scale: float
    spread: float
    source: str
    samples: int
    details: dict

    def summary(self) -> dict:
        return {
            "scale": self.scale,
            "relative_spread": self.spread,
            "source": self.source,
            "samples": self.samples,
            **self.details,
        }


@dataclass
class TurntableRig:
    """The camera relative to the table, up to scale: ``cam_from_table_at_zero`` puts the table origin on
    the axis at the camera's height, the camera on the table's -y side, ``distance`` from the axis."""

    cam_from_table_at_zero: np.ndarray
    axis_in_camera: np.ndarray
    distance: float
    rms_sampson_px: float
    matches: int
    pairs: int
    source: str = "matches"  # "matches", "free_model" (a complete free SfM sweep) or "silhouettes"


# ---------------------------------------------------------------------------------------------- axis


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle_rad)[0]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _unit_from_angles(theta: float, phi: float) -> np.ndarray:
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def _perpendicular_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    reference = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(u, reference)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def _rig_from_params(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = _unit_from_angles(params[0], params[1])
    e1, e2 = _perpendicular_basis(u)
    return u, math.cos(params[2]) * e1 + math.sin(params[2]) * e2


def _sampson(params, pairs, k_inv) -> np.ndarray:
    u, q = _rig_from_params(params)
    out = []
    for delta, x1, x2 in pairs:
        rotation = _rotation(u, delta)
        translation = (np.eye(3) - rotation) @ q
        fundamental = k_inv.T @ _skew(translation) @ rotation @ k_inv
        fx1 = x1 @ fundamental.T
        ftx2 = x2 @ fundamental
        numerator = np.sum(x2 * fx1, axis=1)
        denominator = fx1[:, 0] ** 2 + fx1[:, 1] ** 2 + ftx2[:, 0] ** 2 + ftx2[:, 1] ** 2
        out.append(numerator / np.sqrt(np.maximum(denominator, 1e-12)))
    return np.concatenate(out)


RIG_START_ELEVATIONS_DEG = (5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 65.0)
RIG_LOSS_SCALE_PX = 0.5  # Sampson distance at which a match's pull is halved


def turntable_rig_from_matches(
    matches: Sequence[tuple[float, np.ndarray, np.ndarray]],
    camera_matrix: np.ndarray,
    distance: float = 0.5,
    max_points_per_pair: int = 400,
    seed: int = 0,
) -> TurntableRig:
    """Camera pose relative to the turntable from matched pixels of view pairs, up to scale.

    ``matches``: (angle of view 2 minus angle of view 1 in degrees, pixels in view 1 (N, 2), pixels in
    view 2 (N, 2)) per pair. A point fixed to the table at camera-1 coordinates X is seen by camera 2 at
    R_u(delta) (X - q) + q, with u the table's up axis and q the closest point of the axis, both in
    camera coordinates: three unknowns (u: 2, direction of q: 1; |q| = ``distance`` fixes the scale).
    They are fitted to the Sampson distances of all matches (Cauchy loss) from several upright starts.
    """
    from scipy.optimize import least_squares

    rng = np.random.default_rng(seed)
    prepared = []
    for delta_deg, x1, x2 in matches:
        if abs(math.sin(math.radians(delta_deg))) < 0.02 or len(x1) < 8:
            continue  # no baseline: no constraint on the axis position
        pick = np.arange(len(x1))
        if len(pick) > max_points_per_pair:
            pick = rng.choice(len(x1), max_points_per_pair, replace=False)
        h1 = np.hstack([np.asarray(x1, np.float64)[pick], np.ones((len(pick), 1))])
        h2 = np.hstack([np.asarray(x2, np.float64)[pick], np.ones((len(pick), 1))])
        prepared.append((math.radians(delta_deg), h1, h2))
    if len(prepared) < 2:
        raise ReconstructionError(
            f"scale/rig: only {len(prepared)} view pairs with matches and a baseline; "
            f"cannot recover the camera's pose relative to the turntable"
        )
    k_inv = np.linalg.inv(camera_matrix)
    best = None
    # the camera stands upright looking at the axis, from somewhere between level and steeply above.
    # Starts every 10 deg and a tight Cauchy loss: on a weakly textured plant half the verified
    # matches are wrong (round outlines matched along themselves), and a Huber loss or starts 20 deg
    # apart settle on a rig ~19 deg off (varied seed 3005: 24 % of the matches within 1 px there,
    # 45 % at the true rig)
    for elevation in RIG_START_ELEVATIONS_DEG:
        e = math.radians(elevation)
        u0 = np.array([0.0, -math.cos(e), -math.sin(e)])
        q0 = np.array([0.0, 0.0, 1.0]) - (u0[2]) * u0
        q0 /= np.linalg.norm(q0)
        theta0, phi0 = math.acos(np.clip(u0[2], -1, 1)), math.atan2(u0[1], u0[0])
        e1, e2 = _perpendicular_basis(_unit_from_angles(theta0, phi0))
        psi0 = math.atan2(q0 @ e2, q0 @ e1)
        fit = least_squares(
            _sampson,
            np.array([theta0, phi0, psi0]),
            args=(prepared, k_inv),
            loss="cauchy",
            f_scale=RIG_LOSS_SCALE_PX,
            x_scale=0.1,
            max_nfev=200,
        )
        if best is None or _closer_rig(fit, best):
            best = fit
    u, _ = _rig_from_params(best.x)
    residuals = _sampson(best.x, prepared, k_inv)
    inliers = np.abs(residuals) < 2.0
    rms = float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else math.inf
    pose = rig_from_params(best.x, distance)
    tilt = math.degrees(math.acos(np.clip(-u[1], -1.0, 1.0)))
    log.info(
        "turntable rig from matches",
        pairs=len(prepared),
        matches=int(len(residuals)),
        inlier_fraction=round(float(inliers.mean()), 3),
        rms_sampson_px=round(rms, 3),
        axis_tilt_from_image_up_deg=round(tilt, 2),
    )
    if inliers.mean() < 0.3:
        raise ReconstructionError(
            f"scale/rig: the matches do not fit one camera turning about one axis "
            f"({inliers.mean():.0%} within 2 px): wrong table angles or intrinsics?"
        )
    return TurntableRig(pose, u, distance, rms, int(len(residuals)), len(prepared))


def _close_matches(fit) -> int:
    """Matches within the loss scale of a rig fit (its residuals are the Sampson distances)."""
    return int(np.sum(np.abs(fit.fun) < RIG_LOSS_SCALE_PX))


def _closer_rig(fit, best) -> bool:
    """Whether ``fit`` beats ``best``: more matches within the loss scale, then the lower cost. The
    Cauchy cost alone let a plant whose matches are half wrong pick a rig 23.8 deg off (fresh seed
    3190, stretched: cost 550 with 13.5 % of the matches within 0.5 px, against 600 and 29 % for the
    minimum 1.2 deg from the true axis; its rebuild then missed the reprojection bound at 1.00 px).
    Where the starts found the true rig the two rankings agree (seeds 3068, 3081, 3144, 3148:
    56-67 % within 0.5 px against 6-14 % for the other minima)."""
    closer, current = _close_matches(fit), _close_matches(best)
    if closer != current:
        return closer > current
    return fit.cost < best.cost


def rig_from_params(params: Sequence[float], distance: float) -> np.ndarray:
    """``cam_from_table_at_zero`` for rig parameters (axis polar angles in the camera frame, direction
    of the closest axis point about it); the table origin at the camera's height, the camera on -y."""
    u, q = _rig_from_params(np.asarray(params, dtype=np.float64))
    q_hat = q / np.linalg.norm(q)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([np.cross(q_hat, u), q_hat, u])  # table axes in camera coordinates
    pose[:3, 3] = q_hat * distance
    return pose


def rig_params(cam_from_table_at_zero: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rig_from_params` (up to the distance)."""
    u = cam_from_table_at_zero[:3, 2]
    q = cam_from_table_at_zero[:3, 3] - (cam_from_table_at_zero[:3, 3] @ u) * u
    e1, e2 = _perpendicular_basis(u)
    return np.array([math.acos(np.clip(u[2], -1.0, 1.0)), math.atan2(u[1], u[0]), math.atan2(q @ e2, q @ e1)])


def turntable_rig_from_poses(
    cam_from_world: Mapping[str, np.ndarray],
    angles_deg: Mapping[str, float],
    distance: float = 0.5,
    previous: TurntableRig | None = None,
) -> TurntableRig:
    """The rig of a freely reconstructed sweep (any frame and scale): the axis is the normal of the
    camera centres' circle (pointing up by the turning sense), seen from every camera; the closest
    axis point gives the direction of q. Averaged over the cameras."""
    names = [n for n in cam_from_world if n in angles_deg]
    poses = [np.asarray(cam_from_world[n], dtype=np.float64) for n in names]
    centres = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    axis = turntable_axis_from_centres(centres, [angles_deg[n] for n in names])
    normal, centre = axis["axis"], axis["centre"]
    u = np.mean([p[:3, :3] @ normal for p in poses], axis=0)
    u /= np.linalg.norm(u)
    directions = []
    for pose in poses:
        point = pose[:3, :3] @ centre + pose[:3, 3]
        q = point - (point @ u) * u
        directions.append(q / np.linalg.norm(q))
    q = np.mean(directions, axis=0)
    q -= (q @ u) * u
    pose = np.eye(4)
    q_hat = q / np.linalg.norm(q)
    pose[:3, :3] = np.column_stack([np.cross(q_hat, u), q_hat, u])
    pose[:3, 3] = q_hat * distance
    log.info(
        "turntable rig from the free model",
        cameras=len(names),
        off_circle_rel=round(axis["rms_off_circle_rel"], 5),
        off_plane_rel=round(axis["rms_off_plane_rel"], 5),
    )
    return TurntableRig(
        pose,
        u,
        distance,
        previous.rms_sampson_px if previous else math.nan,
        previous.matches if previous else 0,
        previous.pairs if previous else 0,
        "free_model",
    )


def refine_rig_by_silhouettes(
    rig: TurntableRig,
    masks: Mapping[str, np.ndarray],
    angles_deg: Mapping[str, float],
    camera_matrix: np.ndarray,
    ray_views: int = 8,
    pixels_per_view: int = 150,
    depth_samples: int = 96,
    tolerated_misses: int = 2,
    seed: int = 0,
    ray_masks: Mapping[str, np.ndarray] | None = None,
) -> TurntableRig:
    """Refine the rig on silhouette coherence: with the right poses the ray through every object pixel
    near a silhouette's edge meets the visual hull of the other views; a tilted axis makes rays miss.
    The cost is the mean metric miss of such rays (host.dense.hull_field, ``tolerated_misses`` views
    may disagree: thin leaves vanish edge-on); Nelder-Mead from the match-based rig. Few matches on a
    weakly textured object leave the axis a few degrees off; the outlines pin it down. ``ray_masks``:
    where the rays may start (default: anywhere on the outline)."""
    rng = np.random.default_rng(seed)
    names = sorted(masks, key=lambda n: angles_deg[n])
    chosen = names[:: max(1, len(names) // ray_views)][:ray_views]
    rays = _silhouette_edge_rays(masks, chosen, camera_matrix, pixels_per_view, rng, ray_masks)
    depths = np.linspace(0.3, 2.0, depth_samples) * rig.distance
    cost = _silhouette_miss_cost(
        rig, masks, angles_deg, names, camera_matrix, rays, depths, depth_samples, tolerated_misses
    )
    start = rig_params(rig.cam_from_table_at_zero)
    before = cost(start)
    fit = _nelder_mead_from_rig(cost, start)
    pose = rig_from_params(fit.x, rig.distance)
    change = math.degrees(math.acos(np.clip(pose[:3, 2] @ rig.axis_in_camera, -1.0, 1.0)))
    log.info(
        "turntable rig refined on silhouettes",
        miss_before=round(before, 6),
        miss_after=round(float(fit.fun), 6),
        axis_change_deg=round(change, 3),
        evaluations=fit.nfev,
    )
    return TurntableRig(
        pose, pose[:3, 2].copy(), rig.distance, rig.rms_sampson_px, rig.matches, rig.pairs, "silhouettes"
    )


def silhouette_misses(
    rigs: Sequence[TurntableRig],
    masks: Mapping[str, np.ndarray],
    angles_deg: Mapping[str, float],
    camera_matrix: np.ndarray,
    ray_masks: Mapping[str, np.ndarray] | None = None,
    ray_views: int = 8,
    pixels_per_view: int = 150,
    depth_samples: int = 96,
    tolerated_misses: int = 2,
    seed: int = 0,
) -> list[float]:
    """The silhouette-coherence cost ``refine_rig_by_silhouettes`` minimises (RMS miss of the rays
    near the outlines, in the model's units) of each rig, on the same rays: how well each set of
    poses lets what turns meet its own hull."""
    rng = np.random.default_rng(seed)
    names = sorted(masks, key=lambda n: angles_deg[n])
    chosen = names[:: max(1, len(names) // ray_views)][:ray_views]
    rays = _silhouette_edge_rays(masks, chosen, camera_matrix, pixels_per_view, rng, ray_masks)
    first = rigs[0]
    depths = np.linspace(0.3, 2.0, depth_samples) * first.distance
    cost = _silhouette_miss_cost(
        first, masks, angles_deg, names, camera_matrix, rays, depths, depth_samples, tolerated_misses
    )
    return [cost(rig_params(rig.cam_from_table_at_zero)) for rig in rigs]


def _silhouette_edge_rays(
    masks, chosen, camera_matrix, pixels_per_view, rng, ray_masks=None
) -> dict[str, np.ndarray]:
    """Camera-frame ray directions through random object pixels within 2 px of each chosen view's
    outline (and inside ``ray_masks`` when given)."""
    kernel = np.ones((5, 5), np.uint8)
    k_inv = np.linalg.inv(camera_matrix)
    rays = {}
    for name in chosen:
        mask = (np.asarray(masks[name]) > 0).astype(np.uint8)
        edge = mask & (1 - cv2.erode(mask, kernel))  # object pixels within 2 px of the outline
        if ray_masks is not None:
            edge &= np.asarray(ray_masks[name]).astype(np.uint8)
        v, u = np.nonzero(edge)
        if len(u) == 0:
            continue
        pick = rng.choice(len(u), min(pixels_per_view, len(u)), replace=False)
        rays[name] = np.column_stack([u[pick], v[pick], np.ones(len(pick))]) @ k_inv.T
    return rays


def _silhouette_miss_cost(
    rig, masks, angles_deg, names, camera_matrix, rays, depths, depth_samples, tolerated_misses
):
    """The silhouette-coherence cost of rig parameters: RMS metric miss of the edge rays."""
    from host.dense import _sample, _signed_distance_px
    from host.sfm import turntable_cam_from_table

    signed = {n: _signed_distance_px(masks[n]) for n in names}  # pixels, > 0 inside
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], camera_matrix[1, 2]
    focal = 0.5 * (fx + fy)

    def field(world: np.ndarray, poses: Mapping[str, np.ndarray], skip: str) -> np.ndarray:
        # the visual-hull field of host.dense.hull_field, on distance maps computed once
        per_view = []
        for name in names:
            if name == skip:
                continue
            pose = poses[name]
            cam = world @ pose[:3, :3].T + pose[:3, 3]
            depth = np.maximum(cam[:, 2], 1e-6)
            metric = _sample(signed[name], fx * cam[:, 0] / depth + cx, fy * cam[:, 1] / depth + cy)
            per_view.append(metric * (depth / focal))
        return np.partition(np.array(per_view), tolerated_misses, axis=0)[tolerated_misses]

    def cost(params: np.ndarray) -> float:
        pose0 = rig_from_params(params, rig.distance)
        poses = {n: turntable_cam_from_table(pose0, angles_deg[n]) for n in names}
        total, count = 0.0, 0
        for name, directions in rays.items():
            pose = poses[name]
            cam_points = (directions[:, None, :] * depths[None, :, None]).reshape(-1, 3)
            world = (cam_points - pose[:3, 3]) @ pose[:3, :3]
            reach = field(world, poses, name).reshape(len(directions), depth_samples).max(axis=1)
            total += float(np.sum(np.minimum(reach, 0.0) ** 2))
            count += len(directions)
        return math.sqrt(total / max(count, 1))

    return cost


def _nelder_mead_from_rig(cost, start: np.ndarray):
    """Minimise ``cost`` by Nelder-Mead from ``start`` on a 2-degree initial simplex."""
    from scipy.optimize import minimize

    step = math.radians(2.0)
    simplex = np.array([start, start + [step, 0, 0], start + [0, step, 0], start + [0, 0, step]])
    return minimize(
        cost,
        start,
        method="Nelder-Mead",
        options={"initial_simplex": simplex, "xatol": math.radians(0.02), "fatol": 1e-7, "maxfev": 150},
    )


def turntable_axis_from_centres(centres: np.ndarray, angles_deg: Sequence[float] | None = None) -> dict:
    """Rotation axis of a turntable sweep from its camera centres (N >= 3, any frame): the normal of
    the plane through them, through the centre of the circle they lie on. With ``angles_deg`` the axis
    points up (the table turns counter-clockwise seen from above as the angle grows, so the camera
    goes clockwise round the object). Returns axis, centre, radius and the residuals' rms (off the
    plane and off the circle, relative to the radius)."""
    centres = np.asarray(centres, dtype=np.float64)
    if len(centres) < 3:
        raise ReconstructionError(f"scale/axis: need >= 3 camera centres, got {len(centres)}")
    mean = centres.mean(axis=0)
    _, singular, vt = np.linalg.svd(centres - mean)
    normal = vt[2]
    e1, e2 = vt[0], vt[1]
    xy = np.column_stack([(centres - mean) @ e1, (centres - mean) @ e2])
    # algebraic circle fit: x^2 + y^2 + a x + b y + c = 0
    design = np.column_stack([xy, np.ones(len(xy))])
    a, b, c = np.linalg.lstsq(design, -(xy**2).sum(axis=1), rcond=None)[0]
    centre_xy = np.array([-a / 2, -b / 2])
    radius = math.sqrt(max(centre_xy @ centre_xy - c, 0.0))
    centre = mean + centre_xy[0] * e1 + centre_xy[1] * e2
    if angles_deg is not None:
        order = np.argsort(np.mod(angles_deg, 360.0))
        rel = centres[order] - centre
        turning = np.sum(np.cross(rel[:-1], rel[1:]) @ normal)
        if turning > 0:  # counter-clockwise about the normal: the normal points down
            normal = -normal
    off_plane = (centres - mean) @ normal
    off_circle = np.linalg.norm(xy - centre_xy, axis=1) - radius
    return {
        "axis": normal,
        "centre": centre,
        "radius": radius,
        "rms_off_plane_rel": float(np.sqrt(np.mean(off_plane**2)) / max(radius, 1e-12)),
        "rms_off_circle_rel": float(np.sqrt(np.mean(off_circle**2)) / max(radius, 1e-12)),
    }


# ------------------------------------------------------------------------------------------ object


def scale_from_object_prior(
    pot_surface: np.ndarray, diameter_m: float, height_m: float, slice_fraction: float = 0.01
) -> ScaleEstimate:
    """Scale from a pot of known rim diameter and height, measured on points of its surface (visual
    hull vertices) in a levelled model (z along the turntable axis, any scale and z offset).

    The rim is the widest horizontal slice (above it the hull of a pot closes into the cone no camera
    carves; below it the pot tapers). x/y: the axis-aligned extents of that slice, each against the
    diameter (their geometric mean is ``scale``, their disagreement ``spread``: a round rim seen
    through a sound model is as wide in x as in y). z: the prior height puts the pot's foot, the table
    top, ``height_m`` below the rim: ``details["table_z_model"]``."""
    points = np.asarray(pot_surface, dtype=np.float64)
    if len(points) < 100:
        raise ReconstructionError(f"scale/pot: only {len(points)} points on the pot's surface (need 100)")
    z_low, z_high = np.percentile(points[:, 2], [0.5, 99.5])
    rim, thickness = points, z_high - z_low
    # coarse slices find the widest level, thin ones around it place the rim (the hull narrows fast
    # above it, slowly below): slice thickness 1 % of the span, then 0.5 % of the rim's width
    for _ in range(2):
        centre_z = float(rim[:, 2].mean())
        span = (z_low, z_high) if rim is points else (centre_z - 20 * thickness, centre_z + 20 * thickness)
        thickness = max(slice_fraction * (span[1] - span[0]), 1e-9) if rim is points else thickness
        edges = np.arange(span[0], span[1] + thickness, thickness)
        slice_of = np.digitize(points[:, 2], edges) - 1
        widths = np.zeros(len(edges) - 1)
        for k in range(len(widths)):
            members = points[slice_of == k]
            if len(members) >= 8:
                widths[k] = min(np.ptp(members[:, 0]), np.ptp(members[:, 1]))
        widest = int(np.argmax(widths))
        rim = points[slice_of == widest]
        thickness = 0.005 * widths[widest]
    extent_x, extent_y = float(np.ptp(rim[:, 0])), float(np.ptp(rim[:, 1]))
    factor_x, factor_y = diameter_m / extent_x, diameter_m / extent_y
    scale = math.sqrt(factor_x * factor_y)
    spread = abs(factor_x / factor_y - 1.0)
    rim_z = float(rim[:, 2].mean())  # mid-slice, a quarter of a percent of the width from the top
    table_z = rim_z - height_m / scale
    log.info(
        "scale from pot prior",
        scale=round(scale, 5),
        x_vs_y=round(spread, 4),
        rim_z_model=round(rim_z, 5),
        table_z_model=round(table_z, 5),
        surface_points=len(points),
    )
    return ScaleEstimate(
        scale,
        spread,
        "pot_prior",
        int(len(rim)),
        {"factor_x": factor_x, "factor_y": factor_y, "rim_z_model": rim_z, "table_z_model": table_z},
    )


# ----------------------------------------------------------------------------------------- markers


def detect_markers(image: np.ndarray, dictionary: str = "DICT_4X4_50") -> dict[int, np.ndarray]:
    """ArUco markers in an RGB or grey image: {id: 4x2 corner pixels (OpenCV's order)}, sub-pixel."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    parameters = cv2.aruco.DetectorParameters()
    # AprilTag's edge-fit refinement: on 25 px markers (half-size frames) the corner-based SUBPIX
    # refinement pulls corners inwards, 1.8 % too short an edge; this one is within 0.3 %
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), parameters
    )
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return {}
    found: dict[int, np.ndarray] = {}
    for marker_id, quad in zip(ids.ravel().tolist(), corners, strict=True):
        if marker_id in found:  # the same id twice: ambiguous, keep neither
            found[marker_id] = None
        else:
            found[marker_id] = quad.reshape(4, 2).astype(np.float64)
    return {k: v for k, v in found.items() if v is not None}


def triangulate_views(
    pixels: Sequence[np.ndarray], cam_from_world: Sequence[np.ndarray], camera_matrix: np.ndarray
) -> np.ndarray:
    """Least-squares (DLT) point seen at ``pixels[i]`` by cameras ``cam_from_world[i]``."""
    rows = []
    for pixel, pose in zip(pixels, cam_from_world, strict=True):
        projection = camera_matrix @ np.asarray(pose, dtype=np.float64)[:3, :]
        rows.append(pixel[0] * projection[2] - projection[0])
        rows.append(pixel[1] * projection[2] - projection[1])
    _, _, vt = np.linalg.svd(np.array(rows))
    return vt[-1, :3] / vt[-1, 3]


def scale_from_markers(
    images: Mapping[str, np.ndarray],
    cam_from_world: Mapping[str, np.ndarray],
    camera_matrix: np.ndarray,
    marker_length_m: float,
    dictionary: str = "DICT_4X4_50",
    min_views: int = 2,
) -> ScaleEstimate:
    """Scale from ArUco markers of known edge length: their corners are triangulated with the model's
    cameras from every view that sees them; each of a marker's four edges gives known / reconstructed
    length. The scale is the median over markers and edges; ``spread`` is the median absolute deviation
    relative to it. ``details["corners_model"]`` holds the triangulated corners (a table plane when the
    markers lie on the turntable)."""
    seen: dict[int, list[tuple[str, np.ndarray]]] = {}
    for name, image in images.items():
        if name not in cam_from_world:
            continue
        for marker_id, corners in detect_markers(image, dictionary).items():
            seen.setdefault(marker_id, []).append((name, corners))
    ratios, per_marker, corners_model = [], {}, {}
    for marker_id, sightings in sorted(seen.items()):
        if len(sightings) < min_views:
            continue
        poses = [cam_from_world[name] for name, _ in sightings]
        corners = np.array(
            [triangulate_views([c[i] for _, c in sightings], poses, camera_matrix) for i in range(4)]
        )
        edges = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        marker_ratios = marker_length_m / edges
        ratios.extend(marker_ratios.tolist())
        per_marker[marker_id] = {"views": len(sightings), "scale": float(np.median(marker_ratios))}
        corners_model[marker_id] = corners
    if not ratios:
        raise ReconstructionError(
            f"scale/markers: no {dictionary} marker seen in >= {min_views} registered "
            f"views ({len(seen)} marker id(s) detected at all)"
        )
    ratios = np.array(ratios)
    scale = float(np.median(ratios))
    spread = float(np.median(np.abs(ratios - scale)) / scale)
    log.info(
        "scale from markers",
        scale=round(scale, 6),
        relative_spread=round(spread, 5),
        markers=len(per_marker),
        edges=len(ratios),
    )
    return ScaleEstimate(
        scale, spread, "markers", len(ratios), {"markers": per_marker, "corners_model": corners_model}
    )
