"""The potted plant's width, its extreme points placed by the silhouettes and checked (``width`` in
the turntable summary).

Why: the width is the largest horizontal distance between two points of the plant, and those two
points are leaf tips. A tip tapers to below a pixel, and in the views that see the leaf edge-on it
vanishes from the silhouette over several millimetres; the visual hull keeps a point only when at
most ``tolerated_misses`` views miss it, so a tip missing from more views is carved (the default
plant: 9.5 mm off one tip, the width 11 mm short, while eight views' masks still showed the tip).

What: every hull point that is the plant's extreme in some horizontal direction ``u`` is a tip. In
every view that sees ``u`` across its line of sight, the tip's own part of the mask (what the mask
holds beyond the tip's projection, not explained by the re-projection of the rest of the hull) gives
the pixel that reaches furthest along ``u`` (its edge: half a pixel beyond that pixel's centre). A
pointed tip is that extreme in every such view, so where at least ``tolerated_misses`` + 1 views reach
beyond the hull (as no ``tolerated_misses`` views alone may carve a point, none may move one) the apex
is triangulated from their extreme pixels, views more than ``max_residual_px`` off it dropped, then
again from the half that reach furthest (the others stop short at the tip's sub-pixel tail). The
width is the diameter of the moved tips (its ends are extreme in its direction).

The check (``width.support``): each end of the width must be measured by at least that many views
(not hidden behind other parts' projections, nor cut by the frame's edge: the search is clipped to
the frame, and a silhouette that reaches its edge may go on outside the image), the views that
reach beyond the hull must agree on one apex, and the doubt they leave (the apex's standard error
from the scatter of their extreme pixels plus the half pixel no mask resolves, in metres at the tip)
must stay within ``max_doubt_m`` for both ends together; else the width is not trustworthy, with
the figures. A tip that no mask holds (masks clipped in every view) is beyond any check here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import structlog
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist, squareform

__all__ = ["WidthOptions", "TipReach", "WidthReport", "horizontal_diameter", "place_tip", "supported_width"]

log = structlog.get_logger()

# a silhouette this close to the frame's edge may go on outside the image: the edge row itself and the
# one-pixel gap a dotted sub-pixel tip may leave before it (_reach_px joins such gaps)
FRAME_MARGIN_PX = 2


@dataclass(frozen=True)
class _Cut:
    """_reach_px's answer where the tip's silhouette runs out of the frame: it reaches at least
    ``reach_px`` beyond the hull's tip (to the frame's edge), how much further is unknown."""

    reach_px: float


@dataclass(frozen=True)
class WidthOptions:
    tolerated_misses: int = 2  # as the plant's hull (TurntableOptions.plant_tolerated_misses)
    directions: int = 72  # horizontal directions searched for tips (5 degrees apart)
    # a view measures a tip along u when u moves its projection at least this share of the most any
    # view sees (0.5: u within ~60 degrees of the image plane)
    min_scale_share: float = 0.5
    own_part_m: float = 0.02  # hull within this of the tip is the tip's own leaf, not "another part"
    max_reach_m: float = 0.02  # how far beyond the hull a silhouette is searched (further: hidden)
    min_reach_px: float = 1.0  # a view whose mask reaches this far beyond the hull sees the tip
    max_residual_px: float = 2.0  # a view whose extreme pixel is further off the apex: dropped
    min_agreeing_share: float = 0.5  # of the views that reach beyond the hull, on one apex
    # both ends' doubt together; 3 mm, the plant's height goal (2 % of the default plant is 3.6 mm)
    max_doubt_m: float = 0.003


@dataclass
class TipReach:
    """One tip: the hull's extreme point (inflation taken off), the direction it is extreme in, and
    what the views' silhouettes say beyond it."""

    point: np.ndarray
    direction: np.ndarray
    reaches_m: list[float] = field(default_factory=list)  # one per view that measures it
    footprints_m: list[float] = field(default_factory=list)  # one pixel at the tip in those views
    hidden: int = 0  # views whose silhouette there runs into other parts (ambiguous)
    cut: int = 0  # views whose silhouette there runs out of the frame (may go on outside the image)
    cut_short: int = 0  # of those, views whose silhouette runs on past the placed tip (_check_cut_views)
    unsupported: str = ""  # why the tip cannot be placed (empty: it can)
    extension_m: float = 0.0  # how far the apex lies beyond the hull's point along ``direction``
    apex: np.ndarray | None = None  # triangulated from the views' extreme pixels, when beyond the hull
    beyond: int = 0  # views whose mask reaches beyond the hull there
    rays: int = 0  # views that agree on the apex
    doubt_m: float = 0.0
    supported: bool = False

    def moved(self) -> np.ndarray:
        return self.point if self.apex is None else self.apex

    def summary(self) -> dict:
        return {
            "extension_mm": round(self.extension_m * 1e3, 2),
            "doubt_mm": round(self.doubt_m * 1e3, 2),
            "views": len(self.reaches_m),
            "beyond_views": self.beyond,
            "apex_views": self.rays,
            "hidden_views": self.hidden,
            "cut_views": self.cut,
            "cut_past_views": self.cut_short,
            "supported": self.supported,
        }


@dataclass
class WidthReport:
    hull_width_m: float
    width_m: float
    ends: tuple[TipReach, TipReach]
    tips: int
    problems: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        doubt = sum(end.doubt_m for end in self.ends)
        return {
            "hull_width_mm": round(self.hull_width_m * 1e3, 2),
            "width_mm": round(self.width_m * 1e3, 2),
            "support": {
                "ends": [end.summary() for end in self.ends],
                "doubt_mm": round(doubt * 1e3, 2),
                "tips": self.tips,
            },
        }


def supported_width(
    points: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    inflation: float,
    masks: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    camera_matrix: np.ndarray,
    options: WidthOptions = WidthOptions(),
) -> WidthReport:
    """The width of the plant ``points`` (the part of the hull's inflated surface the width is taken
    of, e.g. above the pot's rim) with its tips moved out to where the silhouettes place them; the
    hull mesh (``vertices``, ``faces``) explains the rest of every mask."""
    points = np.asarray(points, dtype=np.float64)
    hull_width, _ = _diameter(points[:, :2])
    tips = _tips(points, inflation, options.directions)
    views = _projected_views(vertices, faces, masks, poses, camera_matrix)
    _measure_outer_tips(tips, vertices, faces, views, camera_matrix, options)
    # the diameter's ends are extreme in its direction: a tip each (to within 1 - cos 2.5 deg)
    width, (i, j) = _diameter(np.array([tip.moved()[:2] for tip in tips]))
    report = WidthReport(hull_width - 2 * inflation, width, (tips[i], tips[j]), len(tips))
    report.problems = _problems(report, options)
    log.info(
        "plant width",
        step="traits/width",
        hull_mm=round(report.hull_width_m * 1e3, 2),
        width_mm=round(width * 1e3, 2),
        extensions_mm=[round(end.extension_m * 1e3, 2) for end in report.ends],
        doubt_mm=[round(end.doubt_m * 1e3, 2) for end in report.ends],
    )
    return report


def place_tip(
    point: np.ndarray,
    direction: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    masks: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    camera_matrix: np.ndarray,
    options: WidthOptions = WidthOptions(),
) -> TipReach:
    """One tip of the hull (``point``, inflation taken off, extreme along the unit ``direction``: the
    plant's top is its tip along +z) placed by the silhouettes as the width's ends are."""
    point, direction = np.asarray(point, np.float64), np.asarray(direction, np.float64)
    if point.shape != (3,) or direction.shape != (3,) or not np.isfinite([*point, *direction]).all():
        raise ValueError(f"place_tip: point and direction must be 3 finite numbers, got {point}, {direction}")
    norm = float(np.linalg.norm(direction))
    if norm < 1e-9:
        raise ValueError("place_tip: direction must not be zero")
    tip = TipReach(point, direction / norm)
    views = _projected_views(vertices, faces, masks, poses, camera_matrix)
    _measure_tip(tip, vertices, faces, views, camera_matrix, options)
    return tip


def horizontal_diameter(xy: np.ndarray) -> float:
    """Largest distance between two 2-D points."""
    return _diameter(np.asarray(xy, np.float64))[0]


def _diameter(xy: np.ndarray) -> tuple[float, tuple[int, int]]:
    """Largest distance between two 2-D points and their indices."""
    try:
        corners = ConvexHull(xy).vertices
    except Exception:  # scipy's QhullError: fewer than 3 points, or all on a line
        corners = np.arange(len(xy))
    distances = squareform(pdist(xy[corners]))
    a, b = np.unravel_index(int(np.argmax(distances)), distances.shape)
    return float(distances[a, b]), (int(corners[a]), int(corners[b]))


def _measure_outer_tips(tips: list[TipReach], vertices, faces, views, camera_matrix, options) -> None:
    """Measures the tips that may end the width, farthest-reaching first: a tip moves at most
    ``max_reach_m``, so one whose farthest partner is more than twice that short of the width so far
    cannot end it (nor can any tip after it)."""
    farthest = squareform(pdist(np.array([tip.point[:2] for tip in tips]))).max(axis=1)
    best = float(farthest.max())
    for index in np.argsort(-farthest):
        if farthest[index] + 2 * options.max_reach_m < best:
            break
        _measure_tip(tips[index], vertices, faces, views, camera_matrix, options)
        best = max(best, _diameter(np.array([tip.moved()[:2] for tip in tips]))[0])


def _tips(points: np.ndarray, inflation: float, directions: int) -> list[TipReach]:
    """The points extreme in some horizontal direction, each with the mean of its directions; the
    inflated surface's extreme lies ``inflation`` beyond the hull's along that direction."""
    angles = np.linspace(0.0, 2 * np.pi, directions, endpoint=False)
    units = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    extreme = np.argmax(points @ units.T, axis=0)
    tips = []
    for index in np.unique(extreme):
        mean = units[extreme == index].sum(axis=0)
        direction = mean / np.linalg.norm(mean)
        tips.append(TipReach(points[index] - inflation * direction, direction))
    return tips


@dataclass
class _View:
    """One view's mask and the hull's faces projected into it, sorted by their centres' x (a window
    finds its faces by two binary searches)."""

    mask: np.ndarray
    pose: np.ndarray
    corners: np.ndarray  # (F, 3, 2) sorted by centre x
    order: np.ndarray  # face index of each row of ``corners``
    centre_x: np.ndarray
    centre_y: np.ndarray
    half_size: float  # the largest face's half extent (pixels)

    def faces_near(self, low, high) -> np.ndarray:
        """Rows of ``corners`` whose face may overlap the window [low, high)."""
        start, stop = np.searchsorted(self.centre_x, [low[0] - self.half_size, high[0] + self.half_size])
        rows = np.arange(start, stop)
        y = self.centre_y[rows]
        return rows[(y >= low[1] - self.half_size) & (y <= high[1] + self.half_size)]


def _projected_views(vertices, faces, masks, poses, camera_matrix) -> list[_View]:
    views = []
    for name, pose in poses.items():
        if name not in masks:
            continue
        uv, _ = _project(vertices, pose, camera_matrix)
        corners = uv[faces].astype(np.float32)
        centres = corners.mean(axis=1)
        order = np.argsort(centres[:, 0])
        half = float(np.abs(corners - centres[:, None, :]).max()) if len(faces) else 0.0
        views.append(
            _View(
                np.asarray(masks[name]) > 0,
                pose,
                corners[order],
                order,
                centres[order, 0],
                centres[order, 1],
                half,
            )
        )
    return views


def _project(points: np.ndarray, pose: np.ndarray, camera_matrix: np.ndarray):
    cam = np.asarray(points) @ pose[:3, :3].T + pose[:3, 3]
    depth = np.maximum(cam[:, 2], 1e-6)
    uv = (cam[:, :2] / depth[:, None]) * np.diag(camera_matrix)[:2] + camera_matrix[:2, 2]
    return uv, depth


def _measure_tip(tip: TipReach, vertices, faces, views: list[_View], camera_matrix, options) -> None:
    """The tip's silhouette in every view that sees its direction well: where the mask reaches
    beyond the hull, its extreme pixel; the tip's apex triangulated from those, its doubt."""
    ends = np.array([tip.point, tip.point + 1e-3 * tip.direction])
    scales = []
    for view in views:
        uv, _ = _project(ends, view.pose, camera_matrix)
        scales.append((uv, float(np.linalg.norm(uv[1] - uv[0])) * 1e3))
    best = max((scale for _, scale in scales), default=0.0)
    own = np.linalg.norm(vertices - tip.point, axis=1) <= options.own_part_m
    others = ~own[faces].any(axis=1)
    rays, cut_views = [], []
    for view, (uv, scale) in zip(views, scales, strict=True):
        if scale < options.min_scale_share * best:
            continue
        direction = (uv[1] - uv[0]) / (scale * 1e-3)
        found = _reach_px(view, others, uv[0], direction, options.max_reach_m * scale)
        if found is None:
            tip.hidden += 1
            continue
        if isinstance(found, _Cut):
            tip.cut += 1
            cut_views.append((view.pose, uv[0], direction, found.reach_px))
            continue
        reach_px, pixel = found
        tip.reaches_m.append(max(reach_px, 0.0) / scale)
        tip.footprints_m.append(1.0 / scale)
        if reach_px >= options.min_reach_px:
            rays.append((view.pose, pixel, scale, reach_px / scale))
    _decide(tip, rays, camera_matrix, options)
    _check_cut_views(tip, cut_views, camera_matrix, options)


def _check_cut_views(tip: TipReach, cut_views, camera_matrix, options) -> None:
    """Where the tip would leave the frame: a view whose silhouette of the tip runs out of the frame
    says the tip reaches at least that far (to the frame's edge) in that view. The placed tip (or
    the hull's, when the masks did not move it) must project that far too (within
    ``max_residual_px``); more than ``tolerated_misses`` views whose silhouette runs on past it out
    of the frame leave the tip unmeasured (it may lie outside the image)."""
    moved = tip.moved()
    short = 0
    for pose, start, direction, reach_px in cut_views:
        uv, _ = _project(moved[None], pose, camera_matrix)
        if float((uv[0] - start) @ direction) < reach_px - options.max_residual_px:
            short += 1
    tip.cut_short = short
    if tip.supported and short > options.tolerated_misses:
        tip.supported = False
        tip.unsupported = (
            f"cut by the frame's edge: in {short} of the {len(cut_views)} views that lose it at the "
            f"frame's edge its silhouette runs on past where it was placed (want <= "
            f"{options.tolerated_misses}; it may lie outside the image)"
        )


def _decide(tip: TipReach, rays, camera_matrix, options) -> None:
    """A tip is measured by enough views or unsupported; when enough of them see the mask reach
    beyond the hull, the apex is triangulated from their extreme pixels (views more than
    ``max_residual_px`` off it dropped, worst first) and the tip moves out to it."""
    needed = options.tolerated_misses + 1
    tip.supported = len(tip.reaches_m) >= needed
    if not tip.supported:
        tip.unsupported = (
            f"measured by {len(tip.reaches_m)} views ({tip.hidden} hidden behind other parts, {tip.cut} "
            f"cut by the frame's edge; want >= {needed})"
        )
    if tip.footprints_m:  # the half pixel no mask resolves
        tip.doubt_m = 0.5 * float(np.mean(tip.footprints_m))
    if not tip.supported or len(rays) < needed:
        return  # the masks agree with the hull (or cannot say): the tip stays
    tip.beyond = len(rays)
    # a tip is one point: most of the views that reach beyond the hull must agree on it
    enough = max(needed, int(np.ceil(options.min_agreeing_share * len(rays))))
    while len(rays) >= enough:
        apex = _triangulate(rays, camera_matrix)
        residuals = np.array([_residual_px(apex, pose, pixel, camera_matrix) for pose, pixel, _, _ in rays])
        worst = int(np.argmax(residuals))
        if residuals[worst] <= options.max_residual_px:
            break
        rays.pop(worst)
    else:
        tip.supported = False
        tip.unsupported = (
            f"{tip.beyond} views' masks reach beyond the hull there, but fewer than {enough} of them "
            f"agree on one apex (within {options.max_residual_px:g} px)"
        )
        return
    if len(rays) > needed:  # the views that see the tip broadside: the others stop at its sub-pixel tail
        apex = _triangulate(
            sorted(rays, key=lambda ray: -ray[3])[: max(needed, len(rays) // 2)], camera_matrix
        )
    extension = float((apex - tip.point) @ tip.direction)
    footprint = float(np.mean([1.0 / scale for _, _, scale, _ in rays]))
    tip.rays = len(rays)
    # the apex's standard error along the tip from the views' scatter, and the half pixel
    tip.doubt_m = (float(np.sqrt(np.mean(residuals**2) / len(rays))) + 0.5) * footprint
    if np.linalg.norm(apex - tip.point) > options.max_reach_m:  # rays too close to parallel
        tip.supported = False
        tip.unsupported = (
            f"its views pin the apex down poorly ({np.linalg.norm(apex - tip.point) * 1e3:.0f} mm off "
            f"the hull, > {options.max_reach_m * 1e3:.0f} mm)"
        )
        return
    if extension > 0:
        tip.apex, tip.extension_m = apex, extension


def _triangulate(rays, camera_matrix) -> np.ndarray:
    """Least-squares point (linear, DLT) seen at ``pixel`` in each (pose, pixel, _) view."""
    rows = []
    for pose, pixel, _, _ in rays:
        projection = camera_matrix @ pose[:3]
        rows.append(pixel[0] * projection[2] - projection[0])
        rows.append(pixel[1] * projection[2] - projection[1])
    _, _, vt = np.linalg.svd(np.array(rows))
    point = vt[-1]
    return point[:3] / point[3]


def _residual_px(point, pose, pixel, camera_matrix) -> float:
    uv, _ = _project(point[None], pose, camera_matrix)
    return float(np.linalg.norm(uv[0] - pixel))


def _reach_px(view: _View, others_faces: np.ndarray, start, direction, radius_px: float):
    """How far (pixels along ``direction``) the mask reaches beyond ``start`` through pixels that no
    other part of the hull explains, connected to ``start``, and the pixel that reaches furthest
    ((0, start) when the mask stops short of it); None when that region runs into another part's
    projection or the search's edge (the silhouette there cannot be told apart); ``CUT`` when it (or
    ``start``) comes within ``FRAME_MARGIN_PX`` of the frame's edge (a ``_Cut``: the search itself is
    clipped to the frame)."""
    height, width = view.mask.shape
    margin = FRAME_MARGIN_PX
    if not (margin <= start[0] < width - margin and margin <= start[1] < height - margin):
        return _Cut(0.0)  # the hull's tip itself at or beyond the frame's edge
    radius = int(np.ceil(radius_px)) + 3
    centre_x, centre_y = int(round(start[0])), int(round(start[1]))
    # the search clipped to the frame (seed 3216: its top 16-23 px under the frame's top edge, every
    # view's window crossed it and the top counted as measured by none); a silhouette that runs into
    # the frame's edge is refused below, as one that runs into the search's rim
    x0, y0 = max(centre_x - radius, 0), max(centre_y - radius, 0)
    x1, y1 = min(centre_x + radius + 1, width), min(centre_y + radius + 1, height)
    others = _raster(view, others_faces, (x0, y0), (x1, y1))
    ys, xs = np.mgrid[y0:y1, x0:x1]
    along = (xs - start[0]) * direction[0] + (ys - start[1]) * direction[1]
    ahead = (along >= -1.0) & (np.hypot(xs - start[0], ys - start[1]) <= radius)
    free = view.mask[y0:y1, x0:x1] & ~others & ahead
    near = np.hypot(xs - start[0], ys - start[1]) <= 2.5
    seed = free & near
    if not seed.any():
        if (view.mask[y0:y1, x0:x1] & ahead & near).any():
            return None  # the mask goes on there, but other parts' projection covers it
        return 0.0, np.asarray(start, float)  # the mask stops short of the hull's tip here
    # aliased sub-pixel tips are dotted: a one-pixel gap still connects
    joined = cv2.dilate(free.astype(np.uint8), np.ones((3, 3), np.uint8)) & ahead
    _, labels = cv2.connectedComponents(joined.astype(np.uint8))
    keep = np.isin(labels, np.unique(labels[seed & (labels > 0)])) & free
    touching = cv2.dilate(others.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    rim = np.hypot(xs - start[0], ys - start[1]) > radius - 1.5
    if (keep & (touching | rim)).any():
        return None
    # where the tip would leave the frame: a silhouette at its edge may go on outside the image
    frame = (xs < margin) | (xs >= width - margin) | (ys < margin) | (ys >= height - margin)
    if (keep & frame).any():
        return _Cut(max(float(along[keep].max()) + 0.5, 0.0))
    index = int(np.argmax(np.where(keep, along, -np.inf)))
    # the silhouette's edge lies half a pixel beyond the last centre inside it (as in host.dense)
    edge = np.array([xs.flat[index], ys.flat[index]], float) + 0.5 * np.asarray(direction)
    return float(along.flat[index]) + 0.5, edge


def _raster(view: _View, chosen: np.ndarray, low, high) -> np.ndarray:
    """The ``chosen`` faces' projection filled into the window [low, high) (bool, rows x cols)."""
    window = np.zeros((high[1] - low[1], high[0] - low[0]), np.uint8)
    rows = view.faces_near(low, high)
    rows = rows[chosen[view.order[rows]]]
    if len(rows):
        corners = view.corners[rows] - np.asarray(low, np.float32)
        triangles = np.round(corners * 16).astype(np.int32)  # 4 fractional bits
        cv2.fillPoly(window, list(triangles), 1, lineType=cv2.LINE_8, shift=4)
    return window > 0


def _problems(report: WidthReport, options: WidthOptions) -> list[str]:
    """The width's own check: both ends placed by enough views, their doubt within the bound."""
    problems = []
    for name, end in zip(("first", "second"), report.ends, strict=True):
        if not end.supported:
            problems.append(
                f"width: the {name} end of the width is {end.unsupported}: the leaf tip there may be "
                f"carved, width {report.width_m * 1e3:.1f} mm unsupported"
            )
    doubt = sum(end.doubt_m for end in report.ends)
    if doubt > options.max_doubt_m:
        problems.append(
            f"width: the silhouettes leave {doubt * 1e3:.1f} mm of doubt on the width's ends "
            f"(> {options.max_doubt_m * 1e3:.1f} mm; extensions "
            f"{', '.join(f'{end.extension_m * 1e3:.1f}' for end in report.ends)} mm): "
            f"width {report.width_m * 1e3:.1f} mm not trustworthy"
        )
    return problems


def plot_width(points: np.ndarray, report: WidthReport, path) -> None:
    """PNG of the plant from above: the hull's points, every tip where the hull put it and where the
    silhouettes moved it, and the width between its two ends (red when not trustworthy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = np.asarray(points)
    if len(points) > 40000:
        points = points[np.random.default_rng(0).choice(len(points), 40000, replace=False)]
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.scatter(points[:, 0] * 1e3, points[:, 1] * 1e3, s=0.2, c="tab:green", alpha=0.4)
    for end in report.ends:
        start, moved = end.point * 1e3, end.moved() * 1e3
        ax.annotate("", moved[:2], start[:2], arrowprops={"arrowstyle": "->", "color": "tab:blue"})
        ax.plot(*moved[:2], "o", color="tab:blue", ms=4)
    first, second = (end.moved() * 1e3 for end in report.ends)
    colour = "tab:red" if report.problems else "black"
    ax.plot([first[0], second[0]], [first[1], second[1]], "-", color=colour, lw=1)
    doubt = sum(end.doubt_m for end in report.ends) * 1e3
    ax.set_title(
        f"width {report.width_m * 1e3:.1f} mm (hull alone {report.hull_width_m * 1e3:.1f} mm), "
        f"doubt {doubt:.1f} mm{'  NOT TRUSTED' if report.problems else ''}",
        fontsize=9,
    )
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
