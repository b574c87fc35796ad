"""A posed tuber's hull poses: the rig's commanded poses wherever they explain the images as well as
the freely mapped model's do.

Free mapping (host.sfm) of a compact object trades each camera's rotation against its position:
every point lies in a small part of the view, so a camera turned by a tenth of a degree and moved
by its distance times that reprojects them as well. The tracks cannot tell those poses apart, the
visual hull can: each view's silhouette cone lands a fraction of a pixel off and their intersection
shrinks (seed 3005: free cameras 0.12 deg off the commanded ones (median; 0.34 max), tracks 0.388
vs 0.390 px rms, volume -0.76 % on the free poses and +0.01 % on the commanded ones; seed 0:
-0.71 / -0.37 %; the tuber's masks match the rendered outlines to 0.002 px). The rig's calibration
ties every view to one camera and one axis, so where its commanded poses reproject the model's
tracks as well as the free poses (overall and in every view, within ``TRACK_MARGIN``), the hull
and its checks take them, with the points triangulated again on them. Where they do not (a table
that slipped a step, a wrong calibration), the free poses stay and the summary says why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "HullPoses",
    "TrackMargin",
    "choose_hull_poses",
    "model_observations",
    "triangulate",
    "view_residuals",
]


@dataclass(frozen=True)
class TrackMargin:
    """When the commanded poses explain the tracks: their overall rms at most ``ratio`` times the
    free poses' plus ``px``, and in every view the mean residual (what a pose off in that view
    leaves, noise averages out of it) at most ``bias_px`` plus ``sigmas`` standard errors. Seeds 0
    and 3005: the commanded poses' worst view 0.027 / 0.036 px against a bound of ~0.065 px; one
    view turned 0.1 deg off its commanded angle: 0.067 / 0.091 px (0.2 deg: 0.13 / 0.17 px), while
    its rms barely moves (0.35 -> 0.36 px)."""

    ratio: float = 1.1
    px: float = 0.05
    bias_px: float = 0.02
    sigmas: float = 3.0
    min_points: int = 50


@dataclass
class HullPoses:
    """The poses the hull takes, their points and why (``source``: "commanded" or "free")."""

    source: str
    poses: dict[str, np.ndarray]
    points: np.ndarray
    free_rms_px: float = 0.0
    commanded_rms_px: float = 0.0
    worst_view: str | None = None
    worst_bias_px: tuple[float, float] = (0.0, 0.0)  # the worst view's (mean residual, its bound)
    reason: str = ""
    rotation_deg: dict[str, float] = field(default_factory=dict)  # free vs commanded per view

    def summary(self) -> dict:
        turns = list(self.rotation_deg.values())
        return {
            "source": self.source,
            "free_track_rms_px": round(self.free_rms_px, 4),
            "commanded_track_rms_px": round(self.commanded_rms_px, 4),
            "worst_view": self.worst_view,
            "worst_view_bias_px": [round(v, 4) for v in self.worst_bias_px],
            "free_off_commanded_deg_median": round(float(np.median(turns)), 4) if turns else None,
            "free_off_commanded_deg_max": round(float(np.max(turns)), 4) if turns else None,
            "reason": self.reason,
        }


def model_observations(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point index, view name, pixel) of every observation of a pycolmap model's points, the points
    in the model's own order (host.sfm's ``SfmResult.points``); pixels with their centres at integers
    (our intrinsics' convention; COLMAP's are at +0.5)."""
    index, names, pixels = [], [], []
    for k, point in enumerate(model.points3D.values()):
        for element in point.track.elements:
            image = model.images[element.image_id]
            index.append(k)
            names.append(image.name)
            pixels.append(image.points2D[element.point2D_idx].xy)
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2) - 0.5
    return np.asarray(index, np.int64), np.asarray(names), pixels


def _projections(poses: dict, names: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(n, 3, 4) projection matrix of every observation's view."""
    distinct, inverse = np.unique(names, return_inverse=True)
    stack = np.array([matrix @ np.asarray(poses[str(n)])[:3, :] for n in distinct])
    return stack[inverse]


def triangulate(index: np.ndarray, names: np.ndarray, pixels: np.ndarray, poses: dict, matrix) -> np.ndarray:
    """Every point's linear (DLT) triangulation from its observations on ``poses`` (cam_from_world):
    the smallest eigenvector of the sum of its rows' outer products, all points at once."""
    projection = _projections(poses, names, matrix)
    rows_u = pixels[:, 0:1] * projection[:, 2] - projection[:, 0]
    rows_v = pixels[:, 1:2] * projection[:, 2] - projection[:, 1]
    # rows scaled to unit length: each observation weighs the same whatever its depth
    rows_u /= np.linalg.norm(rows_u, axis=1, keepdims=True)
    rows_v /= np.linalg.norm(rows_v, axis=1, keepdims=True)
    count = int(index.max()) + 1 if len(index) else 0
    normal = np.zeros((count, 4, 4))
    np.add.at(
        normal, index, np.einsum("ni,nj->nij", rows_u, rows_u) + np.einsum("ni,nj->nij", rows_v, rows_v)
    )
    vectors = np.linalg.eigh(normal)[1][:, :, 0]
    w = np.where(np.abs(vectors[:, 3]) > 1e-12, vectors[:, 3], 1e-12)
    points = vectors[:, :3] / w[:, None]
    points[np.bincount(index, minlength=count) < 2] = np.nan  # one ray fixes no point
    return points


def view_residuals(index, names, pixels, points: np.ndarray, poses: dict, matrix) -> tuple[float, dict]:
    """(overall rms, per view (rms, length of the mean residual, its standard error)) of the
    observations' reprojection errors in pixels. Noise averages out of a view's mean residual (a few
    hundred observations: ~0.015 px), a pose off in that view does not (0.1 deg: 0.07-0.09 px)."""
    projection = _projections(poses, names, matrix)
    seen = np.all(np.isfinite(points[index]), axis=1)
    index, names, pixels, projection = index[seen], names[seen], pixels[seen], projection[seen]
    homogeneous = np.column_stack([points[index], np.ones(len(index))])
    image = np.einsum("nij,nj->ni", projection, homogeneous)
    depth = np.where(np.abs(image[:, 2]) > 1e-12, image[:, 2], 1e-12)
    residual = image[:, :2] / depth[:, None] - pixels
    squared = np.sum(residual**2, axis=1)
    per_view = {}
    for name in np.unique(names):
        rows = names == name
        rms = float(np.sqrt(squared[rows].mean()))
        per_view[str(name)] = (
            rms,
            float(np.linalg.norm(residual[rows].mean(axis=0))),
            rms / np.sqrt(rows.sum()),
        )
    return float(np.sqrt(squared.mean())) if len(squared) else 0.0, per_view


def _rotation_deg(first: np.ndarray, second: np.ndarray) -> float:
    turn = np.asarray(first)[:3, :3] @ np.asarray(second)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0))))


def choose_hull_poses(
    observations: tuple[np.ndarray, np.ndarray, np.ndarray],
    free: dict[str, np.ndarray],
    commanded: dict[str, np.ndarray],
    matrix: np.ndarray,
    free_points: np.ndarray,
    margin: TrackMargin | None = None,
) -> HullPoses:
    """The commanded poses (and the points triangulated on them) when they explain the tracks within
    ``margin`` (TrackMargin), else the free poses and points. Both sets are judged on points
    triangulated the same way (``triangulate``)."""
    margin = margin or TrackMargin()
    index, names, pixels = observations
    turns = {n: _rotation_deg(free[n], commanded[n]) for n in free if n in commanded}
    keep = np.isin(names, list(turns))
    index, names, pixels = index[keep], names[keep], pixels[keep]
    if len(turns) < len(free):
        return HullPoses("free", dict(free), free_points, reason="views without a commanded pose")
    if len(np.unique(index)) < margin.min_points:
        return HullPoses(
            "free", dict(free), free_points, reason="too few tracks to compare", rotation_deg=turns
        )
    free_rms = view_residuals(
        index, names, pixels, triangulate(index, names, pixels, free, matrix), free, matrix
    )[0]
    points = triangulate(index, names, pixels, commanded, matrix)
    rms, views = view_residuals(index, names, pixels, points, commanded, matrix)
    bound = {n: float(margin.bias_px + margin.sigmas * se) for n, (_, _, se) in views.items()}
    worst = max(views, key=lambda n: views[n][1] - bound[n])
    chosen = HullPoses(
        "commanded",
        {n: np.asarray(commanded[n], np.float64) for n in free},
        _all_points(points, free_points),
        free_rms,
        rms,
        worst,
        (views[worst][1], bound[worst]),
        rotation_deg=turns,
    )
    if rms > margin.ratio * free_rms + margin.px or views[worst][1] > bound[worst]:
        chosen.source, chosen.poses, chosen.points = "free", dict(free), free_points
        chosen.reason = (
            f"the commanded poses reproject the tracks at {rms:.3f} px rms (free poses {free_rms:.3f}), "
            f"view {worst} {views[worst][1]:.3f} px off on average (> {bound[worst]:.3f}): the rig "
            f"moved otherwise than commanded"
        )
    return chosen


def _all_points(triangulated: np.ndarray, free_points: np.ndarray) -> np.ndarray:
    """The points triangulated on the commanded poses, in the free model's order and count (a point
    whose views were all left out keeps its free position)."""
    points = np.asarray(free_points, np.float64).copy()
    count = min(len(points), len(triangulated))
    finite = np.all(np.isfinite(triangulated[:count]), axis=1)
    points[:count][finite] = triangulated[:count][finite]
    return points
