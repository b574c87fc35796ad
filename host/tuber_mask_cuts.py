"""A tuber's masks mended where a shaded side was cut out along a convex stretch of the outline.

A shaded side of about the table's colour is left out of a view's mask by the colours learnt from the
scene; where the cut runs along a convex stretch of the outline the mask stays convex, and the bite
fill (host.tuber_bites, bounded by the mask's convex outline) cannot mend it (seeds 3284, 3444: the
lower outline cut ~10-20 px deep, volume -8 to -12 %). The other views, where that side is lit, still
hold it: their hull projected into the view reaches past the cut. That hull is loose (~2 px past the
true outline all round) and holds the lip under a resting tuber's belly, which no view carves, so it
is only a bound: the outline is moved out, sector by sector round the mask, to the image's own edge
between object and background, found inside that bound:

- a sector counts where the others' hull reaches at least ``MIN_REACH_PX`` past the mask (the loose
  hull's ~2 px is no cut);
- in it the outline is taken out to the outermost distance whose colour gradient is an edge as strong
  as the mask's usual outline (``EDGE_SHARE`` of its median): the object's edge against the table; the
  table beyond it, flat, holds none (the lip under the belly is flat table in shadow, so no edge takes
  the outline there).

Geometry bounds, the image's edge decides; no colour rule.
"""

from __future__ import annotations

import cv2
import numpy as np

from host.masks import _disk
from host.tuber_bites import (
    MIN_VIEWS,
    _checked_camera,
    _checked_points,
    _held_by_the_others,
    _outline_length,
    _projected_box,
)
from host.turntable_masks import _binned_mean, _colour_gradient

__all__ = ["mend_convex_cuts", "moved_to_edge"]

MIN_REACH_PX = 5  # the others' hull reaches ~2 px past a good outline (3284: 2.3 px per outline px)
MAX_REACH_PX = 30  # bites and cuts seen: up to ~20 px deep
EDGE_SHARE = 0.5  # an edge as strong as half the outline's median gradient is the object's edge
SECTORS = 90
# the outline's own edge, blurred by the gradient, reaches 2 px out: an edge found there is no cut
# (3263, a good held tuber, offline: extra 0.004 -> 0.055 px per outline px taking edges from 1 px
# out, 0.009 from 3; 3284: missed 0.28 / 0.33, extra 0.39 / 0.25)
MIN_EDGE_PX = 3
# the others' hull here tolerates one carving view per 6 (the bite fill: per 12): a shaded side lies
# on the same stretch of every view's outline, so the views next to one cut it too (3284, offline on
# its final masks, 3 passes: missed 1.00 px per outline px -> 0.53 at 1 per 12, 0.28 at 1 per 6,
# 0.22 at 1 per 4; extra 0.21 -> 0.24, 0.40, 0.59)
TOLERATED_PER_VIEWS = 6
# passes: a cut mended in one view frees the voxels it carved for the others (3284 at 1 per 12:
# missed 0.68, 0.58, 0.53 after 1, 2, 3)
PASSES = 3


def mend_convex_cuts(
    images,
    masks,
    scene_masks,
    poses,
    matrix,
    points,
    floor_z: float = 0.0,
    voxel_m: float = 0.00125,
    passes: int = PASSES,
) -> dict:
    """The masks, in place, moved out to the image's edge where the other views' hull says a cut was
    made (module doc), over ``passes``; returns a summary (views, added_px, per view the pixels added
    over the outline's length: median and max, views changed, names of those views)."""
    points = _checked_points(points)
    matrix = _checked_camera(matrix, floor_z, voxel_m)
    names = [n for n in masks if n in poses]
    summary = {"views": len(names), "added_px": 0, "median_px": 0.0, "max_px": 0.0, "changed": []}
    if len(names) < MIN_VIEWS:
        return summary
    projected = _projected_box(masks, poses, matrix, points, names, floor_z, voxel_m)
    if projected is None:
        return summary
    tolerated = max(1, round(len(names) / TOLERATED_PER_VIEWS))
    start = {n: masks[n].copy() for n in names}
    gradients = {n: _colour_gradient(images[n]) for n in names}
    for _ in range(max(1, int(passes))):
        held = _held_by_the_others(masks, names, *projected, tolerated)
        mended, added_now = {}, 0
        for name in names:
            mended[name], added = moved_to_edge(
                images[name], masks[name], held[name] & scene_masks[name], gradients[name]
            )
            added_now += added
        masks.update(mended)  # all views judged on the same masks within a pass
        if added_now == 0:
            break
    widths = []
    for name in names:
        added = int((masks[name] & ~start[name]).sum())
        widths.append(added / max(_outline_length(start[name]), 1))
        summary["added_px"] += added
        if added:
            summary["changed"].append(name)
    summary["median_px"] = round(float(np.median(widths)), 3)
    summary["max_px"] = round(float(np.max(widths)), 3)
    return summary


def moved_to_edge(
    image: np.ndarray, mask: np.ndarray, bound: np.ndarray, gradient: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """``mask`` moved out, within ``bound`` (where the other views' hull holds the object), to the
    image's edge in the sectors where that bound reaches MIN_REACH_PX or more past it (module doc;
    ``gradient``: the image's colour gradient, None: computed here). Returns (mask, pixels added)."""
    if mask.sum() < 200:
        return mask, 0
    candidate = bound & ~mask
    candidate = cv2.morphologyEx(candidate.astype(np.uint8), cv2.MORPH_OPEN, _disk(1)) > 0
    if not candidate.any():
        return mask, 0
    distance, labels = cv2.distanceTransformWithLabels(
        (~mask).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    ys, xs = np.nonzero(mask)
    sector_of = np.zeros(labels.max() + 1, int)
    angle = np.arctan2(ys - ys.mean(), xs - xs.mean())
    sector_of[labels[ys, xs]] = ((angle + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
    near = candidate & (distance <= MAX_REACH_PX + 0.5)
    depth = np.rint(distance).astype(int)
    reach = np.zeros(SECTORS, int)
    np.maximum.at(reach, sector_of[labels[near]], depth[near])
    deep = reach >= MIN_REACH_PX
    if not deep.any():
        return mask, 0
    gradient = _colour_gradient(image) if gradient is None else gradient
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    rim = mask & (inside <= 1.5)
    typical = float(np.median(gradient[rim]))
    # the profile outward of every deep sector, over all pixels (not only the bound's): the bound
    # ends a pixel or two past the edge it should hold
    width = MAX_REACH_PX + 3
    band = ~mask & (distance <= MAX_REACH_PX + 2.5)
    index = sector_of[labels[band]] * width + depth[band]
    means = _binned_mean(index, gradient[band], SECTORS * width).reshape(SECTORS, width)
    edge_at = np.zeros(SECTORS, int)  # bins taken, exclusive
    for sector in np.nonzero(deep)[0]:
        profile = means[sector, MIN_EDGE_PX : reach[sector] + 3]
        strong = np.nonzero(profile >= EDGE_SHARE * typical)[0] + MIN_EDGE_PX
        if len(strong):  # the outermost: the shaded skin's own patches lie inside it
            edge_at[sector] = min(int(strong.max()), reach[sector])
    added = candidate & (depth < edge_at[sector_of[labels]]) & (distance <= MAX_REACH_PX + 0.5)
    added = _touching(added, mask)
    if not added.any():
        return mask, 0
    joined = cv2.morphologyEx((mask | added).astype(np.uint8), cv2.MORPH_CLOSE, _disk(1)) > 0
    out = mask | (joined & bound)
    return out, int((out & ~mask).sum())


def _touching(part: np.ndarray, mask: np.ndarray) -> np.ndarray:
    from host.tuber_bites import _touching as touching

    return touching(part, mask)
