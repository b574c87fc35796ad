"""Object masks of a turntable run from its geometry first, its colours second.

1. The scene mask (everything that differs from the empty rig: the border colour of the light box, or
   an empty-rig reference frame) feeds SfM; only what turns with the table yields matches, so the
   sparse points above the table are the object's.
2. The object's box, from those points with a margin, bounds where the object can be: a pixel whose
   ray misses the box (convex: its image is the hull of its projected corners) sees table or
   background, whatever its colour.
3. Colours are learnt from the run itself: Lab mixtures for "object" (pixels where the object's sparse
   points project) and "other" (pixels outside the box's image); inside the box's image a pixel is
   object when the object model explains it better or the other model cannot explain it.
4. Every object point must project inside every mask: the share outside is measured per view, and a
   mask that is too tight is grown (never trusted) until the points fit; the figures go to quality.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.masks import (
    _disk,
    _fill_holes,
    clean_object_mask,
    grow_to_contain,
    learn_scene_colours,
    points_outside_share,
)

__all__ = ["MaskReport", "box_region", "learnt_object_masks", "object_points", "project"]

MAX_SHARE_OUTSIDE = 0.02  # after growing: more object points than this outside a mask is a failure
MAX_GROWN_PX = 6  # a mask that needed more growth than this was wrong, not just tight
MAX_INCONSISTENT_SHARE = 0.08  # more object points than this outside many views' masks is a failure
WEAK_SFM_POINTS = 500  # fewer object points than this: not trusted as colour seeds


@dataclass
class MaskReport:
    views: int
    object_points: int
    inconsistent_points: int  # outside the masks of many views: badly triangulated, not grown for
    colour_samples: tuple[int, int]
    outside_share_before: float  # worst view, before growing
    outside_share_after: float  # worst view, after growing
    views_grown: int
    most_grown_px: int
    problems: list[str]

    def summary(self) -> dict:
        return {
            "views": self.views,
            "object_points": self.object_points,
            "inconsistent_points": self.inconsistent_points,
            "colour_samples": {"object": self.colour_samples[0], "other": self.colour_samples[1]},
            "outside_share_before_max": round(self.outside_share_before, 4),
            "outside_share_after_max": round(self.outside_share_after, 4),
            "views_grown": self.views_grown,
            "most_grown_px": self.most_grown_px,
        }


def project(
    points: np.ndarray, cam_from_world: np.ndarray, matrix: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points in one view."""
    cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = cam[:, 2]
    uv = cam[:, :2] / np.maximum(z, 1e-9)[:, None] * [matrix[0, 0], matrix[1, 1]] + [
        matrix[0, 2],
        matrix[1, 2],
    ]
    return uv, z


def object_points(points: np.ndarray, posed: bool) -> np.ndarray:
    """The sparse points of the object: above the table top in a posed (metric, table at z = 0)
    model; in a pose-less model (table height unknown yet) all of them but the outer 1 %."""
    points = np.asarray(points, np.float64)
    if posed:
        points = points[points[:, 2] > 0.004]
    if len(points) < 20:
        raise ReconstructionError(f"masks/geometry: only {len(points)} sparse points on the object (need 20)")
    # badly triangulated points (few matches on weak texture) would blow the object's box up to the
    # whole table: keep the central 96 % on each axis (the box's margin covers the object's ends)
    low, high = np.percentile(points, [2, 98], axis=0)
    keep = np.all((points >= low) & (points <= high), axis=1)
    return points[keep]


def object_box(points: np.ndarray, posed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Where the object can be: its points' box, widened by a quarter of its size (plus 1 cm when
    metric); posed models never reach below the table top."""
    low, high = points.min(axis=0), points.max(axis=0)
    margin = 0.25 * (high - low).max() + (0.01 if posed else 0.0)
    low, high = low - margin, high + margin
    if posed:
        low[2] = max(low[2], -0.002)
    return low, high


def box_region(shape: tuple[int, int], box, cam_from_world: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Pixels whose rays meet the box: the convex hull of its projected corners."""
    low, high = box
    corners = np.array(
        [[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])]
    )
    uv, z = project(corners, cam_from_world, matrix)
    if np.any(z <= 1e-6):  # the camera is in or behind the box: no bound from it
        return np.ones(shape, bool)
    region = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(region, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return region > 0


def table_radius(scene_masks: dict, poses: dict, matrix: np.ndarray) -> float | None:
    """Radius of the table top (posed models: z = 0, centred on the axis): the largest circle on it
    that stays inside the scene mask all round in most views (a bigger one crosses the background)."""
    radii = np.arange(0.03, 0.6, 0.0025)
    ring = np.linspace(0.0, 2 * np.pi, 180, endpoint=False)
    found = []
    for name in list(poses)[:: max(1, len(poses) // 6)]:
        mask = scene_masks[name]
        best = None
        for radius in radii:
            circle = np.stack([radius * np.cos(ring), radius * np.sin(ring), np.zeros_like(ring)], axis=1)
            uv, z = project(circle, poses[name], matrix)
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            seen = (z > 0) & (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
            if seen.sum() < 90 or mask[v[seen], u[seen]].mean() < 0.97:
                break
            best = radius
        if best is not None:
            found.append(best)
    return float(np.median(found)) if len(found) >= 2 else None


def _table_regions(shape, pose, matrix, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(everything the table can cover: its top and a generous rim below it, the outer half of its
    top, whose shading spans the table's) in one view."""
    ring = np.linspace(0.0, 2 * np.pi, 120, endpoint=False)

    def disc(r: float, z: float) -> np.ndarray:
        return np.stack([r * np.cos(ring), r * np.sin(ring), np.full_like(ring, z)], axis=1)

    covered = np.zeros(shape, np.uint8)
    uv, _ = project(np.concatenate([disc(radius + 0.004, 0.0), disc(radius + 0.004, -0.04)]), pose, matrix)
    cv2.fillConvexPoly(covered, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    outer, inner = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    cv2.fillPoly(outer, [np.round(project(disc(radius - 0.003, 0.0), pose, matrix)[0]).astype(np.int32)], 1)
    cv2.fillPoly(inner, [np.round(project(disc(0.5 * radius, 0.0), pose, matrix)[0]).astype(np.int32)], 1)
    return covered > 0, (outer > 0) & (inner == 0)


def _pixels_at(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (v >= 0) & (u < image.shape[1]) & (v < image.shape[0])
    return image[v[ok], u[ok]]


def learnt_object_masks(
    images: dict[str, np.ndarray],
    scene_masks: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    matrix: np.ndarray,
    sparse_points: np.ndarray,
    *,
    posed: bool,
    thin_parts: bool,
) -> tuple[dict[str, np.ndarray], MaskReport]:
    """Object masks of the registered views (see the module doc). ``thin_parts``: plants (leaves seen
    edge-on are a pixel wide: no opening, no hole filling); otherwise a compact object (a tuber:
    structures much thinner than it, a pin holding it, are opened away)."""
    points = object_points(sparse_points, posed)
    box = points_box = object_box(points, posed)
    rng = np.random.default_rng(0)
    radius = table_radius(scene_masks, poses, matrix) if posed else None
    if radius is not None and len(points) < WEAK_SFM_POINTS:
        # a few badly triangulated points bound nothing: whatever stands on the table top may be object
        box = (np.array([-radius, -radius, -0.002]), np.array([radius, radius, max(box[1][2], 4 * radius)]))

    def some(pixels: np.ndarray, n: int) -> np.ndarray:
        return pixels[rng.choice(len(pixels), min(len(pixels), n), replace=False)] if len(pixels) else pixels

    projected, regions, point_samples, sky_samples, other_samples = {}, {}, [], [], []
    for name, pose in poses.items():
        image = images[name]
        uv, _ = project(points, pose, matrix)
        projected[name] = uv
        regions[name] = box_region(image.shape[:2], box, pose, matrix)
        point_samples.append(_pixels_at(image, uv))
        other_samples.append(some(image[~regions[name]], 3000))
        if radius is not None:
            # not background and not where the table can be: the object seen against the light box
            # (leaves above the table's horizon); the outer ring of the table top: the table itself
            covered, table_ring = _table_regions(image.shape[:2], pose, matrix, radius)
            sky_samples.append(some(image[scene_masks[name] & ~covered], 1500))
            # the object standing on the table hides the ring's far side: where the object's own
            # points' box is seen, the ring's pixels may be the object (its lit side taught to "other"
            # would cut it out of every view it faces)
            table_ring &= scene_masks[name] & ~box_region(image.shape[:2], points_box, pose, matrix)
            other_samples.append(some(image[table_ring], 1500))
    sky = np.concatenate(sky_samples) if sky_samples else np.zeros((0, 3), np.uint8)
    # few sparse points (SfM fell back to the priors) are often badly triangulated ones that land on
    # the table: then the object's colours come from where it is seen against the box alone
    seeds = [sky] if len(points) < WEAK_SFM_POINTS and len(sky) >= 500 else [*point_samples, sky]
    colours = learn_scene_colours(np.concatenate(seeds), np.concatenate(other_samples))
    masks = {}
    for name in poses:
        image = images[name]
        allowed = regions[name] & scene_masks[name]
        raw = np.zeros(allowed.shape, bool)
        raw[allowed] = colours.object_score(image[allowed])
        area = max(int(raw.sum()), 1)
        masks[name] = clean_object_mask(
            raw,
            open_radius=0 if thin_parts else max(1, round(0.03 * np.sqrt(area))),
            fill_holes=not thin_parts,
            keep_fraction=0.002 if thin_parts else 0.05,
        )
    consistent = _consistent_points(masks, projected)
    before, after, grown_views, most = [], [], 0, 0
    for name in poses:
        allowed = regions[name] & scene_masks[name]
        projected[name] = projected[name][consistent]
        masks[name], grown, share_before, share_after = grow_to_contain(masks[name], projected[name], allowed)
        before.append(share_before)
        after.append(share_after)
        grown_views += grown > 0
        most = max(most, grown)
    problems = []
    dropped = 1.0 - float(consistent.mean())
    if dropped > MAX_INCONSISTENT_SHARE:
        problems.append(
            f"masks: {dropped:.1%} of the object's sparse points fall outside the masks of over a quarter "
            f"of the views (> {MAX_INCONSISTENT_SHARE:.0%}): the masks or the points are wrong"
        )
    if max(after) > MAX_SHARE_OUTSIDE:
        worst = max(poses, key=lambda n: points_outside_share(masks[n], projected[n]))
        problems.append(
            f"masks: {max(after):.1%} of the object's sparse points fall outside the mask of {worst} even "
            f"after growing it (> {MAX_SHARE_OUTSIDE:.0%}): the masks miss part of the object"
        )
    elif most > MAX_GROWN_PX:
        problems.append(
            f"masks: a mask had to grow {most} px to hold the object's sparse points (> {MAX_GROWN_PX} px): "
            f"the colours learnt from the scene do not separate the object well"
        )
    report = MaskReport(
        views=len(poses),
        object_points=len(points),
        inconsistent_points=int((~consistent).sum()),
        colour_samples=(colours.object_samples, colours.other_samples),
        outside_share_before=max(before),
        outside_share_after=max(after),
        views_grown=int(grown_views),
        most_grown_px=int(most),
        problems=problems,
    )
    return masks, report


def _consistent_points(masks: dict[str, np.ndarray], projected: dict[str, np.ndarray]) -> np.ndarray:
    """Which object points fit the masks: a mask too tight in one view leaves a point outside in one
    or two views (grown for); a badly triangulated point (weak texture, few matches) lands outside in
    many, and growing every mask until it fits would bloat the hull. Outside in over a quarter of
    the views: not trusted (counted, flagged when many)."""
    outside = np.zeros(len(next(iter(projected.values()))), int)
    for name, mask in masks.items():
        distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
        u, v = np.round(projected[name][:, 0]).astype(int), np.round(projected[name][:, 1]).astype(int)
        seen = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
        far = ~seen
        far[seen] = distance[v[seen], u[seen]] > 1.5
        outside += far
    return outside <= 0.25 * len(masks)


def silhouette_agreement(
    vertices: np.ndarray,
    masks: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    matrix,
    close_px: int = 3,
) -> dict[str, float]:
    """The final mesh's vertices drawn into every view against that view's mask: intersection over
    union per view (a hull carved from consistent masks reprojects onto each of them)."""
    scores = {}
    for name, pose in poses.items():
        uv, z = project(vertices, pose, matrix)
        if np.any(z <= 0):
            continue
        mask = masks[name]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
        drawn = np.zeros(mask.shape, np.uint8)
        drawn[v[ok], u[ok]] = 1
        # the vertices of a voxel-sized mesh lie a few pixels apart: closing joins them into the outline
        drawn = _fill_holes(cv2.morphologyEx(drawn, cv2.MORPH_CLOSE, _disk(close_px)) > 0)
        union = (drawn | mask).sum()
        scores[name] = float((drawn & mask).sum() / union) if union else 0.0
    return scores
