"""Self-checks of a turntable result (host.turntable): each appends its reason to ``quality`` when it
fails (the result is then ``trustworthy: false``) and returns its figures for the summary.

- silhouettes: the final mesh re-projected into every view against that view's mask;
- underside: a hull that reaches far below the object's lowest sparse point and does not stand on
  the table (an object held on a pin: its bottom is an uncarved cone); when that cone was closed by
  the object's own ellipsoid (host.hull_underside), how much the closed bottom depends on the fit;
- underside support: how much the principal axes depend on the part of a resting object below its
  lowest sparse point, which no feature supports and no view sees from below (the uncarved lip
  between the object's belly and the table);
- outline edges: whether the mask's lower outline, seen against the table and decided by colour
  alone, lies on the image's edge (a shaded underside of the table's colour cut away leaves the true
  edge outside the mask and the hull too small);
- outline off edge: whether the outline the hull was carved from lies on flat colour with a strong
  edge a few pixels inside it (table of a skin patch's colour let in: the hull too wide there);
- carved silhouettes (compact objects): how wide a band of each view's mask the other views carved
  away (masks that disagree: a soil patch or a shaded side cut from some views only).
"""

from __future__ import annotations

import math

import numpy as np

from host.sfm import camera_centre
from host.traits import principal_extents, solid_moments
from host.turntable_masks import outline_edge_offset, silhouette_agreement

__all__ = [
    "carved_band_px",
    "check_carved_silhouettes",
    "check_outline_edges",
    "check_outline_off_edge",
    "check_silhouettes",
    "check_top_support",
    "check_underside",
    "check_underside_support",
]


def check_silhouettes(hull, masks, poses, intrinsics, kind: str, options, quality: list[str]) -> dict:
    """The final mesh re-projected into every view against its mask (intersection over union)."""
    # a vertex every voxel: the closing that joins them grows with the voxel's size in pixels
    distance = float(np.median([np.linalg.norm(camera_centre(p)) for p in poses.values()]))
    close_px = max(1, math.ceil(1.5 * intrinsics.matrix[0, 0] * hull.grid.spacing / distance))
    scores = silhouette_agreement(hull.vertices, masks, poses, intrinsics.matrix, close_px)
    if not scores:
        quality.append("silhouettes: the mesh projects into no view")
        return {}
    values = np.array(list(scores.values()))
    worst = min(scores, key=scores.get)
    least = options.min_silhouette_iou_tuber if kind == "tuber" else options.min_silhouette_iou_plant
    if values.min() < least:
        quality.append(
            f"silhouettes: the mesh covers its mask in {worst} with IoU {values.min():.3f} only "
            f"(< {least:.2f}): masks that disagree between views"
        )
    return {
        "iou_min": round(float(values.min()), 4),
        "iou_median": round(float(np.median(values)), 4),
        "worst": worst,
    }


def mesh_silhouette(vertices: np.ndarray, faces: np.ndarray, pose, matrix, shape) -> np.ndarray:
    """The pixels whose centres the mesh's triangles cover in one view, each triangle filled on its
    own (filled together, overlapping ones would cancel) with 1/16 px precision: the outline a mask
    is compared with to a fraction of a pixel. Only the triangles facing the camera: every ray into
    a closed mesh enters through one."""
    import cv2

    cam = vertices @ np.asarray(pose)[:3, :3].T + np.asarray(pose)[:3, 3]
    drawn = np.zeros(shape, np.uint8)
    if np.any(cam[:, 2] <= 1e-6):
        return drawn > 0
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(matrix)[:2] + matrix[:2, 2]
    corners = uv[faces]
    # facing the camera: the outward normal (the winding that gives the mesh a positive volume)
    # against the ray to the triangle
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    outward = 1.0 if np.einsum("ij,ij->i", a, normals).sum() >= 0 else -1.0
    centre = -np.asarray(pose)[:3, :3].T @ np.asarray(pose)[:3, 3]
    facing = outward * np.einsum("ij,ij->i", a - centre, normals) < 0
    for triangle in np.round(corners[facing] * 16).astype(np.int32):
        cv2.fillConvexPoly(drawn, triangle, 1, lineType=cv2.LINE_8, shift=4)
    return drawn > 0


def carved_band_px(vertices, faces, masks: dict, poses: dict, matrix) -> dict[str, float]:
    """Per view, the mean width in pixels of the band of its mask outside the hull's silhouette:
    what the other views carved away from it (the area over the outline's length). Masks and poses
    that agree leave a fraction of a pixel (the voxel's rounding); a view whose mask holds a side
    that others cut off (a soil patch of the table's colour on the outline) leaves a band."""
    import cv2

    bands = {}
    for name, mask in masks.items():
        if name not in poses or not mask.any():
            continue
        drawn = mesh_silhouette(vertices, faces, poses[name], matrix, mask.shape)
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        length = sum(cv2.arcLength(c, True) for c in contours)
        bands[name] = float((mask & ~drawn).sum()) / max(length, 1.0)
    return bands


def check_carved_silhouettes(hull, masks: dict, poses: dict, matrix, options, quality: list[str]) -> dict:
    """A compact object's masks against each other through its hull: the band of each view's mask the
    other views carved away (``carved_band_px``), flagged when the median view's is wider than
    ``options.max_carved_band_px``. Masks that agree leave none (seeds 0, 3005 and the demo: median
    0.000 px, max 0.011), while soil patches and a shaded side cut from some views only left 0.81 px
    (median; max 1.15) on seed 3256, volume -13 %, which no other check flagged once its poses were
    right: the hull is the intersection, so whatever one view cuts, every other view shows."""
    bands = carved_band_px(hull.vertices, hull.faces, masks, poses, matrix)
    if not bands:
        return {}
    values = np.array(list(bands.values()))
    median, worst = float(np.median(values)), max(bands, key=bands.get)
    if median > options.max_carved_band_px:
        quality.append(
            f"silhouettes: the other views carved a band of {median:.2f} px (median view; {bands[worst]:.2f} "
            f"in {worst}) off each view's mask (> {options.max_carved_band_px:.2f} px): the masks disagree "
            f"between views (parts of the object cut from some of them), the hull misses what any one cut"
        )
    return {"median_px": round(median, 4), "max_px": round(float(values.max()), 4), "worst": worst}


def points_on_hull(vertices: np.ndarray, sparse_points: np.ndarray, within_m: float = 0.003) -> np.ndarray:
    """The object's own sparse points: those on the hull's surface (table points lie off it, or under it)."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(vertices).query(sparse_points, distance_upper_bound=within_m)
    return sparse_points[np.isfinite(distance)]


def check_underside(hull, sparse_points, traits, options, quality: list[str]) -> dict:
    """No camera looks up: under an object held above the table (on a pin) the silhouettes leave a
    cone that no view carves, and a shaded underside gives no features. Where the hull reaches far
    below the object's lowest sparse point, its bottom is a guess: flagged."""
    bottom = float(hull.vertices[:, 2].min())
    on_surface = points_on_hull(hull.vertices, sparse_points)
    if len(on_surface) < 20:
        quality.append("underside: too few sparse points on the object to check the hull's bottom")
        return {}
    lowest = float(np.percentile(on_surface[:, 2], 2))
    gap = lowest - bottom
    limit = max(options.max_underside_gap_m, options.max_underside_gap_rel * traits["thickness_m"])

    def box_area(z: float) -> float:
        near = hull.vertices[np.abs(hull.vertices[:, 2] - z) < 0.5 * hull.grid.spacing]
        return float(np.ptp(near[:, 0]) * np.ptp(near[:, 1])) if len(near) > 2 else 0.0

    # resting on the table the hull's foot is broad (the true contact and the lip round it); held
    # above it the foot floats or tapers to the tip of the uncarved cone
    foot_share = box_area(bottom + hull.grid.spacing) / max(
        box_area(0.5 * (bottom + hull.vertices[:, 2].max())), 1e-12
    )
    hanging = bottom > options.max_underside_gap_m / 3 or foot_share < 0.05
    figures = {"hull_bottom_z_m": bottom, "lowest_sparse_z_m": lowest, "gap_m": gap, "foot_share": foot_share}
    closure = hull.notes.get("underside_closure") or {}
    if closure.get("closed"):  # the bottom is the tuber's own ellipsoid: how sure is that?
        _check_closure(closure, options, quality)
    elif gap > limit and hanging:
        refused = f"; not closed: {closure['reason']}" if closure.get("reason") else ""
        quality.append(
            f"underside: the hull reaches {gap * 1e3:.1f} mm below the lowest sparse point (> {limit * 1e3:.1f} "
            f"mm) and does not stand on the table (foot {bottom * 1e3:.1f} mm up, {foot_share:.0%} of the "
            f"middle's width): the object is held above the table and its bottom is not seen{refused}"
        )
    return figures


def _check_closure(closure: dict, options, quality: list[str]) -> None:
    """A bottom closed by the ellipsoid of the seen lower half (host.hull_underside) is an
    extrapolation: flagged when it removed a deeper cone than any closure was checked on (tuning
    seeds: cones of 4-15.5 mm closed within 0.1-0.8 mm of thickness, since the fit leaves out the
    cone's grazing facets), or, held above the table, when a second fit (the seen lower two thirds)
    puts its lowest point elsewhere (a resting object's lowest point is the table's, and
    check_underside_support bounds what its closed lip may still add)."""
    depth, doubt = closure["depth_m"], closure.get("doubt_m")
    resting = bool(closure.get("resting"))
    where = (
        f"the object rests on the table; the unseen lip round its contact was closed by the ellipsoid "
        f"of its seen lower half ({depth * 1e3:.1f} mm removed)"
        if resting
        else f"the object is held above the table; its unseen bottom was closed by the ellipsoid of its "
        f"seen lower half ({depth * 1e3:.1f} mm of uncarved cone removed)"
    )
    if depth > options.max_underside_closure_depth_m:
        quality.append(
            f"underside: {where}, deeper than {options.max_underside_closure_depth_m * 1e3:.1f} mm (deeper "
            f"than any closure was checked on): an extrapolation, its thickness is uncertain"
        )
    elif not resting and (doubt is None or doubt > options.max_underside_closure_doubt_m):
        limit = f"> {options.max_underside_closure_doubt_m * 1e3:.1f} mm"
        if doubt is None:
            shown = f"no second fit, {limit}"
        elif closure.get("doubt_reason"):  # the silhouettes under the cap set the doubt, not the fits
            shown = f"{doubt * 1e3:.1f} mm of doubt, {limit}: {closure['doubt_reason']}"
        else:
            shown = f"{doubt * 1e3:.1f} mm between two fits, {limit}"
        quality.append(f"underside: {where}, which depends on the fit ({shown}): its thickness is uncertain")
    # resting, the table fixes the lowest point and the two fits' disagreement says nothing on its own:
    # on the commanded poses good resting tubers read 1.2-3.5 mm (tuning seeds 3240 3.48 mm at -0.07 %,
    # 3249 1.62 at +0.10 %, 3242 1.22 at -1.14 %) and seed 3256, masks cut into its lower sides at
    # -13 %, 0.0 (its closure removed nothing); masks that cut into a side are what
    # check_carved_silhouettes sees


def check_top_support(hull, sparse_points, options, quality: list[str]) -> dict:
    """The hull's top against the skin's own points under it. Every view looks at the top from the
    side, so its curve is carved by no silhouette and only refined by photo-consistency; the sparse
    points triangulated on the cap say where it is. A top standing well above them is too high, and
    so is the vertical axis (the thickness of a resting tuber)."""
    vertices = hull.vertices
    top = vertices[int(np.argmax(vertices[:, 2]))]
    on_surface = points_on_hull(vertices, sparse_points)
    radius = options.top_cap_radius_rel * float(np.ptp(vertices[:, 0]) + np.ptp(vertices[:, 1])) / 2
    upper = on_surface[:, 2] > 0.5 * (vertices[:, 2].min() + top[2])  # not the bottom under the top
    cap = on_surface[upper & (np.linalg.norm(on_surface[:, :2] - top[:2], axis=1) < radius)]
    if len(cap) < options.min_top_cap_points:
        return {"cap_points": int(len(cap))}
    # a high percentile, not the maximum: one badly triangulated point must not excuse the hull
    supported = float(np.percentile(cap[:, 2], 97))
    gap = float(top[2]) - supported
    if gap > options.max_top_gap_m:
        quality.append(
            f"top: the hull's top stands {gap * 1e3:.1f} mm above the sparse points on its cap (> "
            f"{options.max_top_gap_m * 1e3:.1f} mm; {len(cap)} points within {radius * 1e3:.0f} mm): the top "
            f"is not carved down to the skin, the vertical axis is overestimated"
        )
    return {"cap_points": int(len(cap)), "gap_m": round(gap, 6)}


def check_underside_support(hull, underside: dict, options, quality: list[str]) -> dict:
    """A resting object's principal axes with and without the part below its lowest sparse point:
    the least object the evidence allows keeps the hull above that height and touches the table at
    one point under its centroid; the difference per axis bounds what the unseen underside adds."""
    if "lowest_sparse_z_m" not in underside:
        return {}
    vertices, faces = hull.vertices, hull.faces
    extents, axes = principal_extents(vertices, faces)
    _, centroid, _ = solid_moments(vertices, faces)
    bottom = float(vertices[:, 2].min())
    supported = vertices[vertices[:, 2] >= underside["lowest_sparse_z_m"]]
    if len(supported) < 10:
        return {}
    least = np.vstack([supported, [[centroid[0], centroid[1], bottom]]])
    projected = (least - centroid) @ axes.T
    doubt = extents - (projected.max(axis=0) - projected.min(axis=0))
    worst = int(np.argmax(doubt))
    if doubt[worst] > options.max_underside_axis_doubt_m:
        quality.append(
            f"underside: axis {worst} depends by up to {doubt[worst] * 1e3:.1f} mm (> "
            f"{options.max_underside_axis_doubt_m * 1e3:.1f} mm) on the hull below "
            f"{underside['lowest_sparse_z_m'] * 1e3:.0f} mm, which no sparse point supports and no view "
            f"sees from below: it may be overestimated"
        )
    return {"axis_doubt_m": [round(float(d), 6) for d in doubt]}


def check_outline_edges(images, masks, scene_masks, options, quality: list[str]) -> dict:
    """The mask's lower outline on the image's edge (host.turntable_masks.outline_edge_offset)."""
    ratios = outline_edge_offset(images, masks, scene_masks)
    limit = options.max_outline_edge_ratio
    median = _median_or_flag(
        ratios,
        limit,
        quality,
        lambda m: (
            f"masks: the image's edges run 2-4 px outside the object's lower outline (edge ratio "
            f"{m:.2f} > {limit:.2f} over {len(ratios)} views): the masks cut away a shaded part of the "
            f"table's colour, the hull is too small there"
        ),
    )
    return {} if median is None else {"edge_ratio_median": round(median, 3), "views": len(ratios)}


def _median_or_flag(per_view: dict, limit: float, quality: list[str], reason) -> float | None:
    """The median of a per-view figure (None without views); ``reason(median)`` goes to ``quality``
    when it is above ``limit``."""
    if not per_view:
        return None
    median = float(np.median(list(per_view.values())))
    if median > limit:
        quality.append(reason(median))
    return median


def check_outline_off_edge(images, masks, options, quality: list[str], every: int = 3) -> dict:
    """The outlines the hull was carved from against the image's own edges (host.tuber_masks.
    off_edge_share, searched 16 px in: twice as far as the outline was peeled): per view (every
    ``every``-th) the share of the outline on flat colour with a strong edge inside it."""
    from host.tuber_masks import off_edge_share

    shares = {name: off_edge_share(images[name], masks[name], 16) for name in list(masks)[::every]}
    limit = options.max_outline_off_edge_share
    median = _median_or_flag(
        shares,
        limit,
        quality,
        lambda m: (
            f"masks: {m:.0%} of the object's outline (median over {len(shares)} views) lies on flat "
            f"colour with a strong edge up to 16 px inside it (> {limit:.0%}): the masks took in some of the "
            f"table there, the hull and its axes are too large"
        ),
    )
    return {} if median is None else {"off_edge_share_median": round(median, 3), "views": len(shares)}
