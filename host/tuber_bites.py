"""A tuber's masks mended where one view's colours bit into its outline and the other views refute it.

A soil patch or a shaded underside at the outline, of about the table's colour, is left out of a view's
mask by the colours learnt from the scene (seed 3256: grey soil patches on an olive-grey table, bites
~20 px deep on the lower outline, past the reach of the outline snap; volume -13 %). The same patch
turns through the other views, where it lies elsewhere on the outline or inside the silhouette: the
hull those views carve still holds the bitten part. So each view's mask is grown back where

- a voxel of the object's box survives the masks of all the other views but ``tolerated`` of them
  (a patch stays near the outline over a few neighbouring views, which bite it too), drawn into it;
- the pixel lies within the mask's convex outline (a bite, not the lip under the belly that the hull
  holds below the silhouette) and is neither outside the scene mask nor on the empty light box.

The pixels added are measured over the outline's length (``BiteReport``): geometry decides, not a
colour rule. The same hull judges a growth towards the object's points deeper than host.turntable_masks
allows (``judge_deep_growth``): on the final masks, what the other views' hull holds was a bite, not
table taken for the object, and the growth's flag is withdrawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from host.masks import _disk
from host.turntable_masks import project

__all__ = ["BiteReport", "fill_bites", "growth_held_share", "judge_deep_growth", "mend_bitten_masks"]

# the object's box round its points, each side grown by this share of its size (the outline the bites
# cut lies within it: the points reach the skin, not past it)
BOX_MARGIN = 0.25
MIN_VIEWS = 8  # fewer views leave a hull too loose to refute a bite
# passes: a bite filled in one view frees the voxels it carved for its neighbours' next pass (seed
# 3284, soil patches bitten in several neighbouring views: missed 2.36 px per outline pixel, 1.45
# after one pass, 1.06 after two; a third added nothing more on 3256 and 3284)
PASSES = 2
# a mask grown deeper than host.turntable_masks.MAX_GROWN_PX towards its points is judged on the final
# masks: trusted when the other views' hull holds this share of what the growth added (the colours bit
# where the points landed and the other views refute the bite, which the fill mends wherever it lies;
# seed 3446: 12 px, 1.000 of it held in all 7 grown views, final masks 0.07 px per outline pixel
# missed, volume -1.07 %, flagged before)
MIN_GROWTH_HELD_SHARE = 0.95


def mend_bitten_masks(
    images, masks, scene_masks, poses, matrix, points, floor_z: float = 0.0, voxel_m: float = 0.00125
) -> dict:
    """``fill_bites`` over PASSES, in place on ``masks``, then the lower outline of every view it
    changed snapped to the image's edge again; returns the report's summary."""
    from host.turntable_masks import snap_lower_outline

    mended, report = fill_bites(
        masks, poses, matrix, points, scene_masks, floor_z=floor_z, voxel_m=voxel_m, passes=PASSES
    )
    # a filled bite's edge is the other views' hull, a pixel or two inside the image's edge: the lower
    # outline of the views it changed is snapped to that edge again (seed 3256: missed 0.30 -> 0.16 px
    # per outline pixel, the outline check's edge ratio 0.35 -> 0.23)
    snapped = 0
    for name in report.changed:
        mended[name], added = snap_lower_outline(images[name], mended[name], scene_masks[name])
        snapped += added
    masks.update(mended)
    return {**report.summary(), "snapped_px": snapped}


def judge_deep_growth(report, masks, poses, matrix, points, floor_z: float = 0.0, voxel_m: float = 0.00125):
    """The deep growth of ``report`` (host.turntable_masks.MaskReport: ``deep_growth``, per view the
    pixels a growth deeper than MAX_GROWN_PX added) judged on the final ``masks``: its problem is
    withdrawn when the other views' hull holds at least MIN_GROWTH_HELD_SHARE of those pixels in
    every such view. Returns the share (None: no deep growth, or no hull to judge it by)."""
    grown = getattr(report, "deep_growth", None) or {}
    if not grown:
        return None
    share = growth_held_share(masks, grown, poses, matrix, points, floor_z=floor_z, voxel_m=voxel_m)
    problem = getattr(report, "deep_growth_problem", "")
    if share is not None and share >= MIN_GROWTH_HELD_SHARE and problem in report.problems:
        report.problems.remove(problem)
    return share


def growth_held_share(
    masks,
    grown: dict[str, np.ndarray],
    poses,
    matrix,
    points,
    *,
    floor_z: float = 0.0,
    voxel_m: float = 0.00125,
) -> float | None:
    """The smallest share, over the views in ``grown`` (per view, the pixels a growth added), of those
    pixels that the other views' hull holds (voxels of the object's box kept by all the other views'
    ``masks`` but one per 12 views, as fill_bites builds it); None with too few views or points."""
    points = _checked_points(points)
    matrix = _checked_camera(matrix, floor_z, voxel_m)
    names = [n for n in masks if n in poses]
    if len(names) < MIN_VIEWS or not set(grown) <= set(names):
        return None
    projected = _projected_box(masks, poses, matrix, points, names, floor_z, voxel_m)
    if projected is None:
        return None
    tolerated = max(1, round(len(names) / 12))
    held = _held_by_the_others(masks, names, *projected, tolerated, only=set(grown))
    shares = [float((added & held[n]).sum()) / max(int(added.sum()), 1) for n, added in grown.items()]
    return min(shares)


@dataclass
class BiteReport:
    views: int = 0
    tolerated_views: int = 0
    added_px: int = 0
    per_view_px: dict[str, float] = field(default_factory=dict)  # added over the outline's length
    added_px_per_pass: list[int] = field(default_factory=list)
    changed: set[str] = field(default_factory=set)

    def summary(self) -> dict:
        widths = list(self.per_view_px.values())
        return {
            "views": self.views,
            "tolerated_views": self.tolerated_views,
            "added_px": self.added_px,
            "median_px": round(float(np.median(widths)), 3) if widths else 0.0,
            "max_px": round(float(np.max(widths)), 3) if widths else 0.0,
            "added_px_per_pass": list(self.added_px_per_pass),
        }


def fill_bites(
    masks: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    matrix: np.ndarray,
    points: np.ndarray,
    scene_masks: dict[str, np.ndarray],
    backdrops: dict[str, np.ndarray] | None = None,
    *,
    floor_z: float = 0.0,
    voxel_m: float = 0.00125,
    tolerated: int | None = None,
    passes: int = 1,
) -> tuple[dict[str, np.ndarray], BiteReport]:
    """The masks (new dicts, inputs untouched) with the bites the other views refute filled (module
    doc). ``points``: the sparse model's points in the poses' frame (metres, z up, the table at
    ``floor_z``); ``tolerated``: views that may carve a voxel besides the view itself (None: one per
    12 views); ``passes``: a bite filled in one pass frees the voxels it carved for the next (the
    per-view figures are the first pass's). Returns (masks, report)."""
    points = _checked_points(points)
    matrix = _checked_camera(matrix, floor_z, voxel_m)
    names = [n for n in masks if n in poses]
    report = BiteReport(views=len(names))
    out = {n: m.copy() for n, m in masks.items()}
    if len(names) < MIN_VIEWS:
        return out, report
    tolerated = max(1, round(len(names) / 12)) if tolerated is None else int(tolerated)
    report.tolerated_views = tolerated
    projected = _projected_box(masks, poses, matrix, points, names, floor_z, voxel_m)
    if projected is None:
        return out, report
    pixels, radii = projected
    for step in range(max(1, int(passes))):
        added = _one_pass(out, names, pixels, radii, scene_masks, backdrops, tolerated, report, step == 0)
        report.added_px_per_pass.append(added)
        if added == 0:
            break
    report.added_px = sum(report.added_px_per_pass)
    return out, report


def _one_pass(masks, names, pixels, radii, scene_masks, backdrops, tolerated, report, first) -> int:
    """One pass of fill_bites over every view, in place on ``masks``; returns the pixels added."""
    added = 0
    fills = {}
    for name, refuted in _held_by_the_others(masks, names, pixels, radii, tolerated).items():
        mask = masks[name]
        allowed = scene_masks[name] if backdrops is None else scene_masks[name] & ~backdrops[name]
        bite = refuted & allowed & _convex_outline(mask) & ~mask
        # opened: the convex outline and the voxels' footprints lie a pixel past the mask's own
        # jagged outline all round; a sliver that thin is no bite
        bite = cv2.morphologyEx(bite.astype(np.uint8), cv2.MORPH_OPEN, _disk(2)) > 0
        bite = _touching(bite, mask)
        fills[name] = bite
        if first:
            report.per_view_px[name] = float(bite.sum()) / max(_outline_length(mask), 1)
    for name, bite in fills.items():  # all views judged on the same masks within a pass
        if bite.any():
            masks[name] = masks[name] | bite
            report.changed.add(name)
            added += int(bite.sum())
    return added


def _projected_box(masks, poses, matrix, points, names, floor_z: float, voxel_m: float):
    """(per view, each voxel of the object's box's flat pixel (-1: off the image or behind it); per
    view, a voxel's footprint radius in pixels), projected once for all passes; None when fewer than
    20 of the points are the object's."""
    object_points = _object_points(points, masks, poses, matrix, names, floor_z)
    if len(object_points) < 20:
        return None
    voxels = _box_voxels(object_points, floor_z, voxel_m)
    shape = next(iter(masks.values())).shape
    pixels, radii = [], []
    for name in names:
        uv, z = project(voxels, poses[name], matrix)
        pixels.append(_flat_pixels(uv, z, shape))
        radii.append(max(1, int(np.ceil(0.6 * voxel_m * matrix[0, 0] / max(float(np.median(z)), 1e-6)))))
    return pixels, radii


def _held_by_the_others(masks, names, pixels, radii, tolerated: int, only=None) -> dict[str, np.ndarray]:
    """Per view (``only`` those, None: all), the pixels of the voxels that all the other views' masks
    but ``tolerated`` of them keep: where the other views' hull says the object is."""
    outside = np.stack([~_lookup(masks[n], p) for n, p in zip(names, pixels, strict=True)])
    carved = outside.sum(axis=0)
    held = {}
    for index, name in enumerate(names):
        if only is not None and name not in only:
            continue
        kept = pixels[index][(carved - outside[index] <= tolerated) & (pixels[index] >= 0)]
        held[name] = _drawn(kept, masks[name].shape, radii[index])
    return held


def _checked_camera(matrix, floor_z: float, voxel_m: float) -> np.ndarray:
    """The camera matrix as a finite 3x3 array; the floor and voxel size finite (voxel > 0)."""
    matrix = np.asarray(matrix, np.float64)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise ValueError("tuber bites: the camera matrix must be a finite 3x3 array")
    if not (np.isfinite(floor_z) and np.isfinite(voxel_m) and voxel_m > 0):
        raise ValueError(
            f"tuber bites: floor_z and voxel_m must be finite (voxel_m > 0), got {floor_z}, {voxel_m}"
        )
    return matrix


def _checked_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"tuber bites: points must be an (N, 3) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("tuber bites: the sparse points hold NaN or inf")
    return points


def _flat_pixels(uv: np.ndarray, z: np.ndarray, shape) -> np.ndarray:
    """Per projected point, its pixel's flat index in an image of ``shape`` (-1: off it, or behind)."""
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (z > 0) & (u >= 0) & (v >= 0) & (u < shape[1]) & (v < shape[0])
    return np.where(ok, v * shape[1] + u, -1)


def _lookup(mask: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Per projected point (flat pixel index), whether it lands inside ``mask``."""
    hit = np.zeros(len(flat), bool)
    ok = flat >= 0
    hit[ok] = mask.ravel()[flat[ok]]
    return hit


def _object_points(points, masks, poses, matrix, names, floor_z: float) -> np.ndarray:
    """The sparse points above the table inside the masks of all but two views (the table's points
    fall outside most of them)."""
    above = points[points[:, 2] > floor_z + 0.002]
    inside = np.zeros(len(above), int)
    for name in names:
        uv, z = project(above, poses[name], matrix)
        inside += _lookup(masks[name], _flat_pixels(uv, z, masks[name].shape))
    return above[inside >= len(names) - 2]


def _box_voxels(object_points: np.ndarray, floor_z: float, voxel_m: float) -> np.ndarray:
    """Voxel centres of the object's box: its points' 1-99 % range grown by BOX_MARGIN, down to the
    table (a resting tuber's bitten underside reaches it)."""
    low, high = np.percentile(object_points, 1, axis=0), np.percentile(object_points, 99, axis=0)
    size = np.maximum(high - low, voxel_m)
    low, high = low - BOX_MARGIN * size, high + BOX_MARGIN * size
    low[2] = max(floor_z, low[2] - size[2])
    axes = [np.arange(low[k] + voxel_m / 2, high[k], voxel_m) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _drawn(flat: np.ndarray, shape, radius: int) -> np.ndarray:
    """Voxels' pixels (flat indices) drawn into one view, each widened to its footprint (``radius``)."""
    drawn = np.zeros(shape, np.uint8)
    drawn.ravel()[flat] = 1
    return cv2.dilate(drawn, _disk(radius)) > 0


def _convex_outline(mask: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    hull = np.zeros(mask.shape, np.uint8)
    if contours:
        cv2.fillPoly(hull, [cv2.convexHull(np.concatenate(contours))], 1)
    return hull > 0


def _touching(bite: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The parts of ``bite`` that touch the mask (an island inside the convex outline is no bite)."""
    if not bite.any():
        return bite
    count, labels = cv2.connectedComponents(bite.astype(np.uint8), connectivity=8)
    rim = (cv2.dilate(mask.astype(np.uint8), _disk(1)) > 0) & bite
    touching = np.zeros(count, bool)
    touching[np.unique(labels[rim])] = True
    touching[0] = False
    return touching[labels]


def _outline_length(mask: np.ndarray) -> int:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return sum(len(c) for c in contours)
