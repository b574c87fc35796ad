"""A compact object's masks (a tuber) checked and mended by its own sparse points and box
(host.turntable_masks calls these for objects without thin parts):

- grown only round the points left outside (``grow_towards_points``), and the growth measured over
  the whole outline (``outline_widening_px``): a local bite filled moves it little;
- an outline that lies on flat colour a few pixels outside a strong edge (a skin patch of the table's
  colour at the outline, taught as object, let the table in: seed 3200, 2 px all round, +1.7 / +2.0
  mm on the long axes) peeled in to that edge (``peel_to_edge``), and how much of the final outline
  still lies off the image's edges measured (``off_edge_share``);
- a mask along the outline of the box's image (``box_edge_share``) took the table for the object: the
  colours are learnt again with the pixels geometry puts off the object (``near_table_pixels``)
  taught as "other" (``relearnt_masks``).
"""

from __future__ import annotations

import cv2
import numpy as np

from host.masks import _disk, clean_object_mask, points_outside_share
from host.turntable_masks import _binned_mean, _colour_gradient, _distance_outside, _point_pixels

__all__ = [
    "box_edge_share",
    "fits_points",
    "compact_masks",
    "grow_towards_points",
    "near_table_pixels",
    "object_points_uv",
    "off_edge_share",
    "outline_widening_px",
    "peel_to_edge",
]

# compact objects, grown locally: more added than this over the whole outline's length was a wrong
# mask, not a local bite (2 px all round is ~1.3 mm on each axis of a tuber 0.33 m away at f = 1000 px,
# near the 1.5 mm goal; seed 3102's soil patch at the outline, filled: 1.1 px)
MAX_WIDENING_PX = 2.0
# compact objects: masks that cover more of the outline of the box's image than this (median view)
# took the table for the object: the colours are learnt again with the pixels geometry puts off the
# object taught as "other" (near_table_pixels), kept when they do better (3114: the whole box)
MAX_BOX_EDGE_SHARE = 0.2


def grow_towards_points(
    mask: np.ndarray,
    pixels: np.ndarray,
    allowed: np.ndarray,
    max_share: float = 0.01,
    max_px: int = 12,
    hopeless_share: float = 0.1,
    reach_px: int = 8,
) -> tuple[np.ndarray, int, float, float]:
    """A compact object's mask grown only where its points say it is too tight: two pixels a step
    (within ``allowed``), near (``reach_px``) the points still more than 1.5 px outside, until at most
    ``max_share`` of them is. A patch of the table's colour on the skin at the outline (soil) cuts a
    local bite; growing the whole outline to reach the few points in it inflated every side (seed
    3102: 12 px all round in 19 views, +3.3 mm on the length). Same returns as
    host.masks.grow_to_contain (mask, pixels grown, share before, share after)."""
    before = share = points_outside_share(mask, pixels)
    grown = 0
    while max_share < share <= hopeless_share and grown < max_px:
        far = _distance_outside(mask, pixels) > 1.5
        near = _point_pixels(mask.shape, pixels[far & np.all(np.isfinite(pixels), axis=1)], reach_px)
        step = (cv2.dilate(mask.astype(np.uint8), _disk(2)) > 0) & allowed & near
        if not (step & ~mask).any():
            break
        mask = mask | step
        grown += 2
        share = points_outside_share(mask, pixels)
    return mask, grown, before, share


def outline_widening_px(before: np.ndarray, after: np.ndarray) -> float:
    """The pixels a growth added over the length of the outline it started from: how far the whole
    outline moved on average (a local bite filled moves it little, a growth all round by its width)."""
    added = int((after & ~before).sum())
    if added == 0:
        return 0.0
    contours, _ = cv2.findContours(before.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return added / max(sum(len(c) for c in contours), 1)


def box_edge_share(masks: dict, regions: dict, scene_masks: dict) -> float:
    """The median share of the outline of the box's image (the bound the object's points give, with a
    quarter of its size to spare; within the scene mask) that a mask covers: nil where the mask
    follows the object, most of it when the colours took the table for the object (seed 3114)."""
    shares = []
    for name, mask in masks.items():
        region = regions[name].astype(np.uint8)
        edge = (region > 0) & (cv2.erode(region, _disk(2)) == 0) & scene_masks[name]
        edge[[0, -1], :] = edge[:, [0, -1]] = False  # the image's border is no edge of the box
        if edge.sum() >= 20:
            shares.append(float((edge & mask).sum()) / float(edge.sum()))
    return float(np.median(shares)) if shares else 0.0


def near_table_pixels(uv: np.ndarray, region: np.ndarray) -> np.ndarray:
    """A compact object's surroundings in one view: the pixels of its box's image (``region``) more
    than a margin (15 % of the object's size, plus 4 px) outside the convex hull of its projected
    sparse points. They are the table and the light box by geometry, whatever their colour: the
    table's shades right round the object, which the colours must tell from it (seed 3114: a dark
    purple skin on a dark grey table; the table seeds, far off on its ring, were dropped as
    explained by the skin's dark spots, and the whole box's image became object: +525 % volume)."""
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < region.shape[1]) & (uv[:, 1] < region.shape[0])
    if inside.sum() < 10:
        return np.zeros(region.shape, bool)
    outline = cv2.convexHull(np.round(uv[inside]).astype(np.int32))
    hull = np.zeros(region.shape, np.uint8)
    cv2.fillConvexPoly(hull, outline, 1)
    margin = round(0.15 * np.sqrt(hull.sum()) + 4)
    return region & (cv2.dilate(hull, _disk(margin)) == 0)


def fits_points(masks: dict, projected: dict, hopeless_share: float = 0.1) -> bool:
    """Whether the object's points fit every mask well enough to be grown for (host.masks.grow_to_contain)."""
    return all(points_outside_share(mask, projected[name]) <= hopeless_share for name, mask in masks.items())


def compact_masks(images, scene_masks, regions, projected, colours) -> dict[str, np.ndarray]:
    """A compact object's masks from learnt colours (as in learnt_object_masks): opened (a pin), holes
    filled."""
    masks = {}
    for name in projected:
        allowed = regions[name] & scene_masks[name]
        raw = np.zeros(allowed.shape, bool)
        raw[allowed] = colours.object_score(images[name][allowed])
        radius = max(1, round(0.03 * np.sqrt(max(int(raw.sum()), 1))))
        masks[name] = clean_object_mask(raw, open_radius=radius, fill_holes=True, keep_fraction=0.05)
    return masks


def _inward_profiles(image: np.ndarray, mask: np.ndarray, max_px: int, sectors: int):
    """Per sector of directions round the mask's centre, the mean colour gradient of the mask's pixels
    binned by their distance in from its outline (column 1: the outline itself); with each inner
    pixel's sector and bin, for peeling."""
    ys, xs = np.nonzero(mask)
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    depth = np.rint(inside).astype(int)
    near = mask & (depth <= max_px)
    ny, nx = np.nonzero(near)
    sector = _sector_of(ny, nx, (ys.mean(), xs.mean()), sectors)
    width = max_px + 1
    index = sector * width + np.clip(depth[near], 0, max_px)
    gradient = _colour_gradient(image)
    means = _binned_mean(index, gradient[near], sectors * width).reshape(sectors, width)
    return means, (ny, nx), sector, depth[near]


def _off_edge_sectors(means: np.ndarray, weak: float, min_gain: float) -> tuple[np.ndarray, np.ndarray]:
    """(sectors whose outline lies off the object's edge, the bin of the edge inside them): the
    outline's gradient is weak against that of the whole outline (median sector) and a bin further
    in holds an edge ``min_gain`` times stronger, of the outline's usual strength."""
    outline = np.maximum(means[:, 1], 1e-6)
    typical = float(np.median(means[:, 1]))
    peak = np.argmax(means[:, 2:], axis=1) + 2
    strength = means[np.arange(len(means)), peak]
    off = (outline < weak * typical) & (strength > min_gain * outline) & (strength > weak * typical)
    return off, peak


def peel_to_edge(
    image: np.ndarray,
    mask: np.ndarray,
    max_px: int = 8,
    sectors: int | None = None,
    weak: float = 0.5,
    min_gain: float = 2.0,
    points_uv: np.ndarray | None = None,
    max_table_delta_e: float = 6.0,
) -> tuple[np.ndarray, int]:
    """A compact object's mask peeled in, sector by sector round its centre, to the image's edge where
    its outline lies on flat colour and a strong edge runs up to ``max_px`` inside it: table pixels of
    about a skin patch's colour let in at the outline (seed 3200). A sector's outline is off the edge
    when its gradient is under ``weak`` times the whole outline's (median sector) and a bin further
    in is ``min_gain`` times stronger; the pixels outside that bin are removed. The geometry of the
    object's edge decides, not its colour. ``sectors`` None: one per 1.5 px of outline (a blob a few
    pixels wide is a sector of its own: 90 sectors left half of seed 3200's table in). A soil patch of
    the table's colour on the skin at the outline looks the same (flat colour, the patch's edge
    inside): the object's own sparse points (``points_uv``) tell it, and a sector where one of them
    lies more than a pixel outside the edge is kept (seed 3102: peeled without them, volume -4.7 %).
    So is a shaded underside, whose shade darkens slowly (no edge at the outline) but is not the
    table's colour: a sector is peeled only where what it removes has the colour of the table just
    outside it (within ``max_table_delta_e``, CIELAB; seed 3228: 1078 px of shaded underside peeled,
    volume -2.1 % -> -3.8 %, unflagged). Returns (mask, pixels removed)."""
    if mask.sum() < 200:
        return mask, 0
    if sectors is None:
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        sectors = int(np.clip(sum(len(c) for c in contours) / 1.5, 90, 1440))
    means, (ny, nx), sector, depth = _inward_profiles(image, mask, max_px, sectors)
    off, peak = _off_edge_sectors(means, weak, min_gain)
    if not off.any():
        return mask, 0
    # the edge lies between the peak bin and its stronger neighbour: the peak is table when the
    # outer neighbour is the stronger one
    rows = np.arange(sectors)
    outer = means[rows, peak - 1] > means[rows, np.minimum(peak + 1, max_px)]
    keep_from = peak + ~outer
    if points_uv is not None and len(points_uv):
        off &= ~_sectors_with_points(mask.shape, points_uv, (ny, nx), sector, depth, keep_from, sectors)
    drop = off[sector] & (depth < keep_from[sector])
    unlike = _unlike_the_table(image, mask, (ny[drop], nx[drop]), sector[drop], sectors, max_table_delta_e)
    drop &= ~unlike[sector]
    peeled = mask.copy()
    peeled[ny[drop], nx[drop]] = False
    peeled = clean_object_mask(peeled, open_radius=1, fill_holes=True, keep_fraction=0.5)
    peeled &= mask
    return peeled, int((mask & ~peeled).sum())


def _sector_of(ys: np.ndarray, xs: np.ndarray, centre: tuple[float, float], sectors: int) -> np.ndarray:
    return ((np.arctan2(ys - centre[0], xs - centre[1]) + np.pi) / (2 * np.pi) * sectors).astype(
        int
    ) % sectors


def _unlike_the_table(image, mask, dropped, dropped_sector, sectors: int, max_delta_e: float) -> np.ndarray:
    """Per sector, whether the pixels a peel would remove differ in colour (mean CIELAB, more than
    ``max_delta_e``) from the table 2-4 px outside the outline in that direction."""
    unlike = np.zeros(sectors, bool)
    if len(dropped_sector) == 0:
        return unlike
    ys, xs = np.nonzero(mask)
    centre = (ys.mean(), xs.mean())
    outside = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    oy, ox = np.nonzero((outside >= 1.5) & (outside <= 4.5))
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    means = []
    for rows, cols, where in (
        (dropped[0], dropped[1], dropped_sector),
        (oy, ox, _sector_of(oy, ox, centre, sectors)),
    ):
        count = np.bincount(where, minlength=sectors)
        sums = np.stack([np.bincount(where, lab[rows, cols, c], minlength=sectors) for c in range(3)], axis=1)
        means.append((sums / np.maximum(count, 1)[:, None], count > 0))
    (inner, has_inner), (table, has_table) = means
    unlike[has_inner & has_table] = np.linalg.norm(inner - table, axis=1)[has_inner & has_table] > max_delta_e
    return unlike


def _sectors_with_points(shape, points_uv, near_pixels, sector, depth, keep_from, sectors) -> np.ndarray:
    """Per sector, whether one of the object's points projects more than a pixel outside the edge
    found in it (a point on the edge itself, a rim point, rounds either way)."""
    sector_at = np.full(shape, -1, int)
    depth_at = np.zeros(shape, int)
    sector_at[near_pixels], depth_at[near_pixels] = sector, depth
    u, v = np.round(points_uv[:, 0]).astype(int), np.round(points_uv[:, 1]).astype(int)
    ok = (u >= 0) & (v >= 0) & (u < shape[1]) & (v < shape[0])
    hit_sector, hit_depth = sector_at[v[ok], u[ok]], depth_at[v[ok], u[ok]]
    hit = hit_sector >= 0
    outside_edge = hit_depth[hit] < keep_from[hit_sector[hit]] - 1
    held = np.zeros(sectors, bool)
    held[hit_sector[hit][outside_edge]] = True
    return held


def object_points_uv(points: np.ndarray, masks: dict, poses: dict, matrix, misses: int = 2) -> dict:
    """Per view, the pixels of the sparse points that are the object's: inside its masks in all but
    ``misses`` views (the table's points fall outside most of them)."""
    projected, inside = {}, np.zeros(len(points), int)
    for name, mask in masks.items():
        cam = points @ poses[name][:3, :3].T + poses[name][:3, 3]
        ahead = cam[:, 2] > 1e-6
        uv = (cam[:, :2] / np.where(ahead, cam[:, 2], 1.0)[:, None]) * np.diag(matrix)[:2] + matrix[:2, 2]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = ahead & (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
        hit = np.zeros(len(points), bool)
        hit[ok] = mask[v[ok], u[ok]]
        inside += hit
        projected[name] = uv
    mine = inside >= len(masks) - misses
    return {name: uv[mine] for name, uv in projected.items()}


def off_edge_share(image: np.ndarray, mask: np.ndarray, max_px: int = 8, sectors: int = 90) -> float:
    """The share of a silhouette's outline (sectors round its centre) that lies on flat colour with a
    strong edge up to ``max_px`` inside it (as ``peel_to_edge`` decides): a silhouette too wide there."""
    if mask.sum() < 200:
        return 0.0
    means = _inward_profiles(image, mask, max_px, sectors)[0]
    return float(_off_edge_sectors(means, 0.5, 2.0)[0].mean())
