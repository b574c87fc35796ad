"""Object masks of a turntable run from its geometry first, its colours second.

1. The scene mask (everything that differs from the empty rig: the border colour of the light box, or
   an empty-rig reference frame) feeds SfM; only what turns with the table yields matches, so the
   sparse points above the table are the object's.
2. The object's box, from those points with a margin, bounds where the object can be: a pixel whose
   ray misses the box (convex: its image is the hull of its projected corners) sees table or
   background, whatever its colour.
3. Colours are learnt from the run itself: Lab mixtures for "object" (pixels where the object's sparse
   points project) and "other" (pixels outside the box's image, and the table's own pixels: the outer
   ring of its top and its side, the table found at z = 0 in a posed model, from its far edge in a
   pose-less one); inside the box's image a pixel is object when the object model explains it better
   or the other model cannot explain it.
4. Every object point must project inside every mask: the share outside is measured per view, and a
   mask that is too tight is grown (never trusted) until the points fit; the figures go to quality.
   A point that projects onto the empty light box (outside the scene mask) in two or more views is
   refuted by the images themselves (nothing there stops a ray: a wrong match that fitted its two
   rays): it seeds no colour, bounds nothing and is no evidence against a mask; such points are
   counted, and flagged when many. A point on the light box in one view only is not judged there.
5. Thin parts (plants): a leaf seen edge-on is thinner than a pixel and comes out as a dotted line;
   its fragments are kept when they chain to the object across gaps of a few pixels
   (host.masks.clean_object_mask's ``link_px``) rather than dropped as specks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.masks import (
    _disk,
    _fill_holes,
    clean_object_mask,
    fill_small_holes,
    grow_to_contain,
    learn_scene_colours,
    points_outside_share,
)

__all__ = ["MaskReport", "box_region", "learnt_object_masks", "object_points", "project"]

MAX_SHARE_OUTSIDE = 0.02  # after growing: more object points than this outside a mask is a failure
MAX_GROWN_PX = 6  # a mask that needed more growth than this was wrong, not just tight
# plants: fewer points than this outside one view's mask are no evidence of a missed part, whatever
# their share (dim plants keep 45-150 points; tuning seed 3034: 3 of 131 in one view, 2.3 %, nothing
# outside the hull, every trait within 0.8 mm); the hull's own check counts the same way
# (host.turntable_plant_checks.MIN_POINTS)
MIN_MISSED_POINTS = 5
MAX_INCONSISTENT_SHARE = 0.08  # more object points than this outside many views' masks is a failure
MIN_REFUTING_VIEWS = 2  # a point on the empty light box in this many views is not on the object
MAX_REFUTED_SHARE = 0.35  # more sparse points refuted than this: the sparse model itself is doubtful
BACKDROP_TOLERANCE_PX = 1.5  # a point this far outside the scene mask is on the light box
# posed plants: the bare table (host.table_pixels) is taken out only when the colours hold this share
# of it (seed 3032: most of it; fresh seeds 3053, 3063, whose pots the drop lost: the colours had kept
# the table out, main found their rims within 0.7 mm)
BARE_TABLE_HELD_SHARE = 0.2
THIN_SPECK_PX = 24  # thin parts: holes this small are a surface's flecks, not background seen through
THIN_LINK_PX = 2  # thin parts: fragments within 2 x this many pixels of the object are kept
WEAK_SFM_POINTS = 500  # fewer object points than this: not trusted as colour seeds
TYPICAL_CAMERA_DISTANCE_M = 0.5  # sizes margins and search steps in pose-less (unscaled) models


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
    table_fit: dict | None = None  # pose-less runs: the table fitted with the rig
    refuted_points: int = 0  # sparse points on the empty light box in >= MIN_REFUTING_VIEWS views
    sparse_points: int = 0  # all sparse points the refutation judged
    widest_growth_px: float = 0.0  # compact objects: the growth's added pixels over the outline's length
    box_edge_share: float = 0.0  # compact objects: median share of the box's image's outline in a mask
    bare_table_dropped_px: int = 0  # posed plants: the bare table's pixels taken out (host.table_pixels)
    # compact objects: per view grown deeper than MAX_GROWN_PX, the pixels the growth added, and the
    # problem that growth raised (judged again on the final masks: host.tuber_bites.judge_deep_growth)
    deep_growth: dict = field(default_factory=dict, repr=False)
    deep_growth_problem: str = ""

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
            "widest_growth_px": self.widest_growth_px,
            "box_edge_share": self.box_edge_share,
            "bare_table_dropped_px": self.bare_table_dropped_px,
            "refuted_points": self.refuted_points,
            "sparse_points": self.sparse_points,
            **({"table_fit": self.table_fit} if self.table_fit else {}),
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


@dataclass(frozen=True)
class TableTop:
    """The turntable's top: a disc of ``radius`` at height ``z`` centred on the axis, in the model's
    units; ``unit`` is one metre's worth of them (1 in a posed, metric model; in a pose-less one the
    camera's distance against a typical rig's: it only sizes margins and search steps)."""

    z: float
    radius: float
    unit: float
    # whether the table bounds the object (points above it, the box not below it) and by how much
    # (metres' worth): a posed model's z = 0 and a table fitted with the rig do; a far edge found on
    # a rig that may be off only seeds colours
    bounds: bool = True
    margin: float = 0.004
    fit_summary: dict | None = field(default=None, compare=False)  # a table fitted with the rig


def object_points(points: np.ndarray, table: TableTop | None) -> np.ndarray:
    """The sparse points of the object: above the table top when it is known; otherwise all of them
    but the outer 2 % on each axis."""
    points = np.asarray(points, np.float64)
    if table is not None:
        points = points[points[:, 2] > table.z + table.margin * table.unit]
    if len(points) < 20:
        raise ReconstructionError(f"masks/geometry: only {len(points)} sparse points on the object (need 20)")
    # badly triangulated points (few matches on weak texture) would blow the object's box up to the
    # whole table: keep the central 96 % on each axis (the box's margin covers the object's ends)
    low, high = np.percentile(points, [2, 98], axis=0)
    keep = np.all((points >= low) & (points <= high), axis=1)
    return points[keep]


def object_box(points: np.ndarray, table: TableTop | None) -> tuple[np.ndarray, np.ndarray]:
    """Where the object can be: its points' box, widened by a quarter of its size (plus 1 cm), never
    below the table top when it is known."""
    low, high = points.min(axis=0), points.max(axis=0)
    margin = 0.25 * (high - low).max() + (0.01 * table.unit if table is not None else 0.0)
    low, high = low - margin, high + margin
    if table is not None:
        low[2] = max(low[2], table.z - max(0.002, table.margin - 0.002) * table.unit)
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


def table_radius(
    scene_masks: dict, poses: dict, matrix: np.ndarray, z: float = 0.0, unit: float = 1.0
) -> float | None:
    """Radius of the table top at height ``z`` (centred on the axis): the largest circle there that
    stays inside the scene mask all round in most views (a bigger one crosses the background)."""
    radii = np.arange(0.03, 0.6, 0.0025) * unit
    ring = np.linspace(0.0, 2 * np.pi, 180, endpoint=False)
    circles = np.stack(
        [np.outer(radii, np.cos(ring)), np.outer(radii, np.sin(ring)), np.full((len(radii), len(ring)), z)],
        axis=-1,
    ).reshape(-1, 3)
    found = []
    for name in list(poses)[:: max(1, len(poses) // 6)]:
        mask = scene_masks[name]
        uv, depth = project(circles, poses[name], matrix)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        seen = (depth > 0) & (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
        hit = np.zeros(len(u), bool)
        hit[seen] = mask[v[seen], u[seen]]
        seen, hit = seen.reshape(len(radii), -1), hit.reshape(len(radii), -1)
        fits = (seen.sum(axis=1) >= 90) & (hit.sum(axis=1) >= 0.97 * np.maximum(seen.sum(axis=1), 1))
        first_miss = int(np.argmin(fits)) if not fits.all() else len(radii)
        if first_miss > 0:
            found.append(radii[first_miss - 1])
    return float(np.median(found)) if len(found) >= 2 else None


def find_table(scene_masks: dict, poses: dict, matrix: np.ndarray, posed: bool) -> TableTop | None:
    """The table top: at z = 0 in a posed model. In a pose-less one (z along the axis, the cameras
    at z = 0, unknown scale) by its far edge (host.turntable_masks.far_edge_fit)."""
    if posed:
        radius = table_radius(scene_masks, poses, matrix)
        return TableTop(0.0, radius, 1.0) if radius is not None else None
    return far_edge_fit(scene_masks, poses, matrix)


def far_edge_fit(
    scene_masks: dict, poses: dict, matrix: np.ndarray, min_score: float = 0.5
) -> TableTop | None:
    """The table top of a pose-less model from its far edge: the far half of a circle on the axis
    (height z, radius r) must run along the scene mask's outline, object inside, light box just
    beyond. Its near half is often out of the frame, and circles inside the mask fit a band of
    heights; the far edge's curve (apex and sides, an ellipse whose flattening depends on its height)
    fits one. The pot's rim is such a circle too, and the pot hides the middle of the table's far
    edge: the table is the widest circle that fits at least half as well as the best. None when no
    circle fits ``min_score`` of its far half."""
    from host.sfm import camera_centre

    distance = float(np.median([np.linalg.norm(camera_centre(p)[:2]) for p in poses.values()]))
    unit = distance / TYPICAL_CAMERA_DISTANCE_M
    heights = np.linspace(-0.05, -1.2, 116) * distance  # below the cameras, as far as a rig reaches
    radii = np.arange(0.03, 0.6, 0.0025) * unit
    names = list(poses)[:: max(1, len(poses) // 6)]
    scores = np.array(
        [[_far_edge_score(scene_masks, poses, matrix, z, radii, n) for n in names] for z in heights]
    )
    scores = scores.mean(axis=1)  # (heights, radii)
    if scores.max() < min_score:
        return None
    good = np.argwhere(scores >= max(min_score, 0.5 * scores.max()))
    k, j = good[np.argmax(radii[good[:, 1]])]
    return TableTop(float(heights[k]), float(radii[j]), unit, bounds=False)


def _far_edge_score(scene_masks, poses, matrix, z: float, radii: np.ndarray, name: str, step_px: float = 3.0):
    """Per radius: the share of a circle's far half (farther from the camera than its centre) that
    lies in the scene mask with the light box ``step_px`` beyond it (away from the circle's centre)."""
    mask = scene_masks[name]
    pose = poses[name]
    ring = np.linspace(0.0, 2 * np.pi, 120, endpoint=False)
    circles = np.stack(
        [np.outer(radii, np.cos(ring)), np.outer(radii, np.sin(ring)), np.full((len(radii), len(ring)), z)],
        axis=-1,
    ).reshape(-1, 3)
    uv, depth = project(circles, pose, matrix)
    centre_uv, centre_depth = project(np.array([[0.0, 0.0, z]]), pose, matrix)
    direction = uv - centre_uv
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
    beyond = uv + step_px * direction
    height, width = mask.shape

    def lookup(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.round(points[:, 0]).astype(int), np.round(points[:, 1]).astype(int)
        seen = (u >= 0) & (v >= 0) & (u < width) & (v < height)
        value = np.zeros(len(points), bool)
        value[seen] = mask[v[seen], u[seen]]
        return seen, value

    seen_on, on = lookup(uv)
    seen_beyond, past = lookup(beyond)
    far = (depth > centre_depth[0]) & (depth > 0)
    fits = far & seen_on & seen_beyond & on & ~past
    far, fits = far.reshape(len(radii), -1), fits.reshape(len(radii), -1)
    return fits.sum(axis=1) / np.maximum(far.sum(axis=1), 1)


def _table_regions(shape, pose, matrix, table: TableTop, side: bool) -> tuple[np.ndarray, np.ndarray]:
    """(everything the table can cover: its top and a generous rim below it; the table's own pixels:
    the outer half of its top, whose shading spans the table's, and its side below the top's edge,
    shaded otherwise) in one view."""
    ring = np.linspace(0.0, 2 * np.pi, 120, endpoint=False)
    radius, unit = table.radius, table.unit

    def disc(r: float, dz: float) -> np.ndarray:
        return np.stack([r * np.cos(ring), r * np.sin(ring), np.full_like(ring, table.z + dz)], axis=1)

    covered = np.zeros(shape, np.uint8)
    rims = np.concatenate([disc(radius + 0.004 * unit, 0.0), disc(radius + 0.004 * unit, -0.04 * unit)])
    cv2.fillConvexPoly(covered, cv2.convexHull(np.round(project(rims, pose, matrix)[0]).astype(np.int32)), 1)
    outer, inner = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    top = disc(radius - 0.003 * unit, 0.0)
    cv2.fillPoly(outer, [np.round(project(top, pose, matrix)[0]).astype(np.int32)], 1)
    cv2.fillPoly(inner, [np.round(project(disc(0.5 * radius, 0.0), pose, matrix)[0]).astype(np.int32)], 1)
    whole_top = np.zeros(shape, np.uint8)
    cv2.fillPoly(
        whole_top, [np.round(project(disc(radius + 0.003 * unit, 0.0), pose, matrix)[0]).astype(np.int32)], 1
    )
    ring = (outer > 0) & (inner == 0)
    return covered > 0, ring | ((covered > 0) & (whole_top == 0)) if side else ring


def _off_table(shape: tuple[int, int], pose: np.ndarray, matrix: np.ndarray, table: TableTop | None):
    """The pixels the table cannot cover (its top and side): seen against the light box, where the
    scene mask alone tells the object; None (anywhere) when the table is not known."""
    if table is None:
        return None
    return ~_table_regions(shape, pose, matrix, table, side=False)[0]


def _point_pixels(shape: tuple[int, int], uv: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """Boolean image: the pixels within ``radius_px`` of the projected points (a point on a leaf a pixel
    wide may round onto its neighbour)."""
    seeds = np.zeros(shape, np.uint8)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (v >= 0) & (u < shape[1]) & (v < shape[0])
    seeds[v[ok], u[ok]] = 1
    return cv2.dilate(seeds, _disk(radius_px)) > 0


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
    table: TableTop | None = None,
) -> tuple[dict[str, np.ndarray], MaskReport]:
    """Object masks of the registered views (see the module doc). ``thin_parts``: plants (leaves seen
    edge-on are a pixel wide: no opening, no hole filling); otherwise a compact object (a tuber:
    structures much thinner than it, a pin holding it, are opened away). ``table``: the table top
    when already found (pose-less runs: fitted with the rig, host.turntable_table)."""
    from host import tuber_masks as tuber  # compact objects (it imports this module)

    table = table or find_table(scene_masks, poses, matrix, posed)
    backdrops = {name: light_box_pixels(images[name], scene_masks[name]) for name in poses}
    refuted = refuted_points(sparse_points, backdrops, poses, matrix)
    try:
        points, box, points_box = _object_geometry(
            np.asarray(sparse_points)[~refuted], table, posed, thin_parts
        )
    except ReconstructionError:  # too few left to bound the object (a sparse pose-less model): all of
        points, box, points_box = _object_geometry(sparse_points, table, posed)  # them, as before
    projected = {name: project(points, pose, matrix)[0] for name, pose in poses.items()}
    regions = {name: box_region(images[name].shape[:2], box, pose, matrix) for name, pose in poses.items()}
    colours = _learn_colours(
        images, scene_masks, poses, matrix, table, posed, points, projected, regions, points_box
    )
    bare = _bare_table(images, scene_masks, poses, matrix, table, points) if thin_parts and posed else None
    if bare is not None and bare.held_share(images, regions, scene_masks, colours) < BARE_TABLE_HELD_SHARE:
        bare = None  # the colours keep the table out: nothing to take (a drop there bites table-grey pots)
    masks = {}
    for name in poses:
        image = images[name]
        allowed = regions[name] & scene_masks[name]
        raw = np.zeros(allowed.shape, bool)
        raw[allowed] = colours.object_score(image[allowed])
        if bare is not None:
            raw, _ = bare.drop(name, raw, image, colours.object_model)
        area = max(int(raw.sum()), 1)
        masks[name] = clean_object_mask(
            raw,
            open_radius=0 if thin_parts else max(1, round(0.03 * np.sqrt(area))),
            fill_holes=not thin_parts,
            keep_fraction=0.002 if thin_parts else 0.05,
            link_px=THIN_LINK_PX if thin_parts else 0,
            seeds=_point_pixels(allowed.shape, projected[name]) if thin_parts else None,
            link_within=_off_table(allowed.shape, poses[name], matrix, table) if thin_parts else None,
        )
        if thin_parts:  # (holes are filled whole for compact objects)
            masks[name] = fill_small_holes(masks[name], THIN_SPECK_PX)
    wild = 0.0 if thin_parts else tuber.box_edge_share(masks, regions, scene_masks)
    if wild > tuber.MAX_BOX_EDGE_SHARE:
        relearnt = _learn_colours(
            images, scene_masks, poses, matrix, table, posed, points, projected, regions, points_box, True
        )
        again = tuber.compact_masks(images, scene_masks, regions, projected, relearnt)
        if tuber.box_edge_share(again, regions, scene_masks) < wild and tuber.fits_points(again, projected):
            colours, masks = relearnt, again
    report = _grow_and_check(masks, projected, regions, scene_masks, backdrops, local=not thin_parts)
    report.colour_samples = (colours.object_samples, colours.other_samples)
    report.box_edge_share = round(wild, 4)
    report.bare_table_dropped_px = bare.dropped if bare is not None else 0
    _report_refuted(report, refuted)
    return masks, report


class _BareTable:
    """The bare table's pixels per view and their colours (host.table_pixels), for plant masks."""

    def __init__(self, pixels: dict, colours):
        self.pixels, self.colours, self.dropped = pixels, colours, 0

    def held_share(self, images, regions, scene_masks, colours) -> float:
        """The share of the bare table's pixels that the colour decision puts in the object."""
        held = total = 0
        for name, bare in self.pixels.items():
            candidates = bare & regions[name] & scene_masks[name]
            total += int(bare.sum())
            held += int(colours.object_score(images[name][candidates]).sum())
        return held / max(total, 1)

    def drop(self, name: str, raw: np.ndarray, image: np.ndarray, object_model):
        from host.table_pixels import drop_bare_table

        raw, dropped = drop_bare_table(raw, image, self.pixels[name], self.colours, object_model)
        self.dropped += dropped
        return raw, dropped


def _bare_table(images, scene_masks, poses, matrix, table: TableTop | None, points) -> _BareTable | None:
    """The table top seen bare in a posed run (host.table_pixels); None without a table or with too
    few such pixels to learn its colours from."""
    from host import table_pixels

    if table is None or not table.bounds:
        return None
    pixels = {
        name: table_pixels.bare_table_pixels(images[name].shape[:2], pose, matrix, table, points)
        & scene_masks[name]
        for name, pose in poses.items()
    }
    samples = np.concatenate([images[name][pixels[name]] for name in poses])
    if len(samples) < table_pixels.MIN_BARE_PIXELS:
        return None
    return _BareTable(pixels, table_pixels.TableColours(samples))


def _object_geometry(sparse_points: np.ndarray, table: TableTop | None, posed: bool, plant: bool = False):
    """(object points, the box the object can be in, the box of its points above the table).
    ``plant``: a plant's box reaches up to its points trimmed by their neighbours, not by their rank
    (host.plant_points), posed or on a pose-less table fitted with the rig (pose-less seed 3201: the
    two top leaves were the highest 2 % of the points, the box stopped under them, height -36 mm)."""
    from host.plant_points import plant_points

    bounding_table = table if table is not None and table.bounds else None
    points = object_points(sparse_points, bounding_table)
    box = object_box(points, bounding_table)
    if plant and bounding_table is not None:  # only the box's top: a wider box would hide
        # the table's ring from the colour seeds (seeds 3044-3063: 9 pots lost in a table kept)
        box[1][2] = max(
            box[1][2], object_box(plant_points(sparse_points, bounding_table), bounding_table)[1][2]
        )
    # where the object may hide the table's ring (the ring's seeds skip it): the object's box above
    # the table (unclamped, a pose-less box spans the whole table and would leave no seeds)
    points_box = box if bounding_table is not None or table is None else object_box(points, table)
    if bounding_table is not None and len(points) < WEAK_SFM_POINTS:
        # a few badly triangulated points bound nothing: whatever stands on the table top may be object
        r, z = table.radius, table.z
        box = (
            np.array([-r, -r, z - max(0.002, table.margin - 0.002) * table.unit]),
            np.array([r, r, max(box[1][2], z + 4 * r)]),
        )
    return points, box, points_box


def _learn_colours(
    images, scene_masks, poses, matrix, table, posed, points, projected, regions, points_box, compact=False
):
    """Lab mixtures of "object" (where its sparse points project; where it is seen against the light
    box above the table's horizon) and "other" (outside the box's image; the table's outer ring and,
    pose-less, its side; ``compact`` objects also the box's image away from their points:
    host.tuber_masks.near_table_pixels)."""
    from host import tuber_masks as tuber  # compact objects (it imports this module)

    rng = np.random.default_rng(0)

    def some(pixels: np.ndarray, n: int) -> np.ndarray:
        return pixels[rng.choice(len(pixels), min(len(pixels), n), replace=False)] if len(pixels) else pixels

    point_samples, sky_samples, other_samples, sure_samples = [], [], [], []
    for name, pose in poses.items():
        image = images[name]
        point_samples.append(_pixels_at(image, _off_rim(projected[name])))
        other_samples.append(some(image[~regions[name]], 3000))
        if compact:
            sure_samples.append(some(image[tuber.near_table_pixels(projected[name], regions[name])], 1500))
        if table is None:
            continue
        # not background and not where the table can be: the object seen against the light box
        # (leaves above the table's horizon); the outer ring of the table top: the table itself;
        # the side's seeds: pose-less runs only (where nothing else keeps the table out; on the
        # default posed tuber they cost ~0.15 % of volume)
        covered, table_ring = _table_regions(image.shape[:2], pose, matrix, table, side=not posed)
        sky_samples.append(some(image[scene_masks[name] & ~covered], 1500))
        # the object standing on the table hides the ring's far side: where the object's own
        # points' box is seen, the ring's pixels may be the object (its lit side taught to "other"
        # would cut it out of every view it faces)
        table_ring &= scene_masks[name]
        if points_box is not None:
            table_ring &= ~box_region(image.shape[:2], points_box, pose, matrix)
        other_samples.append(some(image[table_ring], 1500))
    sky = np.concatenate(sky_samples) if sky_samples else np.zeros((0, 3), np.uint8)
    # few sparse points (SfM fell back to the priors) are often badly triangulated ones that land on
    # the table: then the object's colours come from where it is seen against the box alone
    seeds = [sky] if len(points) < WEAK_SFM_POINTS and len(sky) >= 500 else [*point_samples, sky]
    sure = np.concatenate(sure_samples) if sure_samples else None
    return learn_scene_colours(np.concatenate(seeds), np.concatenate(other_samples), sure_other=sure)


def _off_rim(uv: np.ndarray, clearance_px: float = 2.0) -> np.ndarray:
    """The projected object points at least ``clearance_px`` inside their own convex outline. A
    point on the object's rim in this view projects onto the silhouette's edge, where a fraction of
    a pixel of triangulation error shows what is behind it: seeded as "object", the table's colour
    enters the object's model (on the default tuber 4 % of the seeds, a pixel-wide seam of table
    along its upper outline in every view, +0.1 % of volume)."""
    if len(uv) < 10:
        return uv
    outline = cv2.convexHull(uv.astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(outline, (float(u), float(v)), True) for u, v in uv])
    kept = uv[inside >= clearance_px]
    return kept if len(kept) >= 0.5 * len(uv) else uv


def _distance_outside(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Per projected point (N, 2 pixels): its distance outside ``mask`` in pixels (0 inside; inf off
    the image)."""
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    seen = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
    out = np.full(len(uv), np.inf, np.float32)
    out[seen] = distance[v[seen], u[seen]]
    return out


def light_box_pixels(image: np.ndarray, scene_mask: np.ndarray, delta_e: float = 12.0) -> np.ndarray:
    """The pixels that show the empty light box: outside the scene mask and, in the image itself,
    within ``delta_e`` (CIELAB) of the light box's colour (the median of the image border). Both
    must hold: a scene mask that cut part of the object away (a shadow taken for background) leaves
    the object's own colour there, which no ray can pass."""
    lab = cv2.cvtColor(np.asarray(image, np.uint8).astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    border = np.concatenate([lab[:8].reshape(-1, 3), lab[-8:].reshape(-1, 3)])
    colour = np.median(
        np.concatenate([border, lab[:, :8].reshape(-1, 3), lab[:, -8:].reshape(-1, 3)]), axis=0
    )
    return ~np.asarray(scene_mask, bool) & (np.linalg.norm(lab - colour, axis=2) < delta_e)


def _on_backdrop(backdrop: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Which projected points land on the empty light box: in the image, and more than
    ``BACKDROP_TOLERANCE_PX`` from any pixel that is not ``backdrop`` (light_box_pixels)."""
    distance = _distance_outside(~backdrop, uv)
    return np.isfinite(distance) & (distance > BACKDROP_TOLERANCE_PX)


def refuted_points(
    points: np.ndarray, backdrops: dict[str, np.ndarray], poses: dict[str, np.ndarray], matrix: np.ndarray
) -> np.ndarray:
    """Boolean per sparse point: it projects onto the empty light box (``backdrops``: light_box_pixels
    per view) in at least ``MIN_REFUTING_VIEWS`` views. A ray through a light-box pixel meets nothing:
    a point there is not on the object in that view (a wrong match that fitted its own two rays,
    which a posed triangulation cannot refuse)."""
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros(0, bool)
    votes = np.zeros(len(points), int)
    for name, pose in poses.items():
        uv, depth = project(points, pose, matrix)
        votes += _on_backdrop(backdrops[name], uv) & (depth > 0)
    return votes >= MIN_REFUTING_VIEWS


def _report_refuted(report: MaskReport, refuted: np.ndarray) -> None:
    """The refuted points' figures into ``report``, and a problem when they are many."""
    report.refuted_points, report.sparse_points = int(refuted.sum()), len(refuted)
    report.refuted = refuted  # per sparse point, for the plant's hull check (host.turntable_plant_checks)
    share = float(refuted.mean()) if len(refuted) else 0.0
    if share > MAX_REFUTED_SHARE:
        report.problems.append(
            f"masks: {share:.1%} of the sparse points ({report.refuted_points} of {len(refuted)}) project "
            f"onto the empty light box in {MIN_REFUTING_VIEWS} or more views (> {MAX_REFUTED_SHARE:.0%}): "
            f"the sparse points are mostly wrong matches (or the scene mask took the object for the light "
            f"box): they bound and seed nothing reliably"
        )


def _grow_and_check(masks, projected, regions, scene_masks, backdrops, local: bool = False) -> MaskReport:
    """Masks grown (in place) until the consistent object points fit, and the checks of module doc
    step 4 (colour samples filled in by the caller). A point on the light box in a view is not judged
    in that view: no mask may hold the light box (growth stays inside the scene mask). ``local``
    (compact objects): grown only round the points left outside (host.tuber_masks.grow_towards_points)."""
    from host import tuber_masks as tuber  # compact objects (it imports this module)

    judged = {name: ~_on_backdrop(backdrops[name], projected[name]) for name in masks}
    consistent = _consistent_points(masks, projected, judged)
    before, after, grown_views, most, widest = [], [], 0, 0, 0.0
    kept, added = {}, {}
    for name in masks:
        allowed = regions[name] & scene_masks[name]
        kept[name] = projected[name][consistent & judged[name]]
        grow = tuber.grow_towards_points if local else grow_to_contain
        tight = masks[name]
        masks[name], grown, share_before, share_after = grow(tight, kept[name], allowed)
        before.append(share_before)
        after.append(share_after)
        grown_views += grown > 0
        most = max(most, grown)
        widest = max(widest, tuber.outline_widening_px(tight, masks[name]))
        if local and grown > MAX_GROWN_PX:
            added[name] = masks[name] & ~tight
    problems = []
    dropped = 1.0 - float(consistent.mean())
    if dropped > MAX_INCONSISTENT_SHARE:
        problems.append(
            f"masks: {dropped:.1%} of the object's sparse points fall outside the masks of over a quarter "
            f"of the views (> {MAX_INCONSISTENT_SHARE:.0%}): the masks or the points are wrong"
        )
    worst = max(masks, key=lambda n: points_outside_share(masks[n], kept[n]))
    missed = round(max(after) * len(kept[worst]))
    if max(after) > MAX_SHARE_OUTSIDE and (local or missed >= MIN_MISSED_POINTS):
        problems.append(
            f"masks: {max(after):.1%} of the object's sparse points ({missed}) fall outside the mask of "
            f"{worst} even after growing it (> {MAX_SHARE_OUTSIDE:.0%}): the masks miss part of the object"
        )
    elif local and widest > tuber.MAX_WIDENING_PX:
        problems.append(
            f"masks: growing the masks to hold the object's sparse points widened one by {widest:.1f} px "
            f"over its whole outline (> {tuber.MAX_WIDENING_PX} px; locally up to {most} px): the colours "
            f"learnt from the scene do not separate the object well"
        )
    elif most > MAX_GROWN_PX:  # grown locally too: a deep bite where points landed says the colours
        # may have bitten where none did (seed 3201: grown 8 px, volume -3.6 %, trusted without this);
        # a compact object's posed run judges it again on its final masks (host.tuber_bites)
        problems.append(
            f"masks: a mask had to grow {most} px to hold the object's sparse points (> {MAX_GROWN_PX} px): "
            f"the colours learnt from the scene do not separate the object well"
        )
    report = MaskReport(
        views=len(masks),
        object_points=len(consistent),
        inconsistent_points=int((~consistent).sum()),
        colour_samples=(0, 0),
        outside_share_before=max(before),
        outside_share_after=max(after),
        views_grown=int(grown_views),
        most_grown_px=int(most),
        problems=problems,
        widest_growth_px=round(widest, 2),
    )
    if added and problems and problems[-1].startswith(f"masks: a mask had to grow {most} px"):
        report.deep_growth, report.deep_growth_problem = added, problems[-1]
    return report


def _consistent_points(
    masks: dict[str, np.ndarray], projected: dict[str, np.ndarray], judged: dict[str, np.ndarray]
) -> np.ndarray:
    """Which object points fit the masks: a mask too tight in one view leaves a point outside in one
    or two views (grown for); a badly triangulated point (weak texture, few matches) lands outside in
    many, and growing every mask until it fits would bloat the hull. Outside in over a quarter of
    the views: not trusted (counted, flagged when many). Only the views that judge a point count."""
    outside = np.zeros(len(next(iter(projected.values()))), int)
    for name, mask in masks.items():
        outside += (_distance_outside(mask, projected[name]) > 1.5) & judged[name]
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


def outline_edge_offset(
    images: dict[str, np.ndarray],
    masks: dict[str, np.ndarray],
    scene_masks: dict[str, np.ndarray],
    every: int = 3,
) -> dict[str, float]:
    """Whether the object's outline against the table sits on the image's edge: per view (every
    ``every``-th), the mean colour gradient 2-4 px outside the mask's lower outline (the part seen
    against the table, decided by colour alone) over the mean gradient on the outline. A mask that
    follows the object's edge leaves little edge outside it (a ratio well under 0.3); one that cut
    away a shaded underside of the table's colour leaves the true edge outside it."""
    ratios = {}
    for name in list(masks)[::every]:
        mask = masks[name]
        if mask.sum() < 50:
            continue
        gradient = _colour_gradient(images[name])
        inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
        outside = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        rows = np.nonzero(mask)[0]
        centre, bottom = rows.mean(), rows.max()
        lower = np.zeros(mask.shape, bool)
        lower[int(centre + 0.3 * (bottom - centre)) :] = True
        lower &= scene_masks[name] | mask  # seen against the table, not against the light box
        on_outline = lower & ((mask & (inside <= 1.5)) | (~mask & (outside <= 1.0)))
        beyond = lower & ~mask & (outside >= 1.5) & (outside <= 4.5)
        if on_outline.sum() < 20 or beyond.sum() < 20:
            continue
        ratios[name] = float(gradient[beyond].mean() / max(gradient[on_outline].mean(), 1e-6))
    return ratios


def _colour_gradient(rgb: np.ndarray) -> np.ndarray:
    """Magnitude of the Lab colour gradient (lightly smoothed against sensor noise)."""
    lab = cv2.GaussianBlur(cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB), (0, 0), 1.0)
    total = np.zeros(rgb.shape[:2], np.float32)
    for channel in range(3):
        total += cv2.Sobel(lab[..., channel], cv2.CV_32F, 1, 0) ** 2
        total += cv2.Sobel(lab[..., channel], cv2.CV_32F, 0, 1) ** 2
    return np.sqrt(total)


def snap_lower_outline(
    image: np.ndarray,
    mask: np.ndarray,
    scene_mask: np.ndarray,
    max_px: int = 8,
    min_gain: float = 1.5,
    sectors: int = 90,
) -> tuple[np.ndarray, int]:
    """A compact object's mask with its lower outline (the part seen against the table, which
    ``outline_edge_offset`` checks) moved out to the image's edge where that edge lies outside it:
    a shaded underside of about the table's colour is left out by a colour model, but its edge
    against the table is still the strongest one near the outline. The pixels outside within
    ``max_px`` are grouped by the direction (one of ``sectors`` round the mask's centre) of their
    nearest outline pixel and binned by their distance to it; in a sector where one bin's mean colour
    gradient exceeds ``min_gain`` times that on the outline, the pixels before that bin are added.
    Returns (mask, pixels added); a mask already on its edge is returned unchanged."""
    ys, xs = np.nonzero(mask)
    if len(ys) < 50:
        return mask, 0
    distance, labels = cv2.distanceTransformWithLabels(
        (~mask).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    lower = np.zeros(mask.shape, bool)
    lower[int(ys.mean() + 0.3 * (ys.max() - ys.mean())) :] = True
    band = lower & scene_mask & ~mask & (distance <= max_px + 0.5)
    if not band.any():
        return mask, 0
    # the direction of every mask pixel from the centre, by its distance-transform label
    sector_of = np.zeros(labels.max() + 1, int)
    angle = np.arctan2(ys - ys.mean(), xs - xs.mean())
    sector_of[labels[ys, xs]] = ((angle + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    gradient = _colour_gradient(image)
    width = max_px + 1
    index = sector_of[labels[band]] * width + np.rint(distance[band]).astype(int)
    means = _binned_mean(index, gradient[band], sectors * width).reshape(sectors, width)
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    rim = mask & (inside <= 1.5)
    on_rim = _binned_mean(sector_of[labels[rim]], gradient[rim], sectors)
    on_outline = np.maximum(means[:, 1], on_rim)
    peak = np.argmax(means[:, 1:], axis=1) + 1
    strong = means[np.arange(sectors), peak] > min_gain * np.maximum(on_outline, 1e-6)
    # the edge lies between the peak bin and its stronger neighbour: the peak is object when that
    # neighbour is the outer one
    rows = np.arange(sectors)
    outer = means[rows, np.minimum(peak + 1, max_px)] * (peak < max_px)
    reach = np.where(strong, peak + (outer > means[rows, peak - 1]), 0)  # bins taken, exclusive
    added = np.zeros(mask.shape, bool)
    added[band] = np.rint(distance[band]) < reach[sector_of[labels[band]]]
    if not added.any():
        return mask, 0
    # closed, then opened: single pixels reaching further than their neighbours make a ragged
    # outline and a rough hull (surface area), not more object
    joined = cv2.morphologyEx((mask | added).astype(np.uint8), cv2.MORPH_CLOSE, _disk(1))
    snapped = _fill_holes(mask | (cv2.morphologyEx(joined, cv2.MORPH_OPEN, _disk(2)) > 0))
    return snapped, int((snapped & ~mask).sum())


def _binned_mean(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Mean of ``values`` per ``index`` bin (0 where a bin is empty)."""
    sums = np.bincount(index, values, minlength=size)
    counts = np.bincount(index, minlength=size)
    return sums / np.maximum(counts, 1)
