"""One tuber from its track: fused partial cloud, traits, and the checks behind them.

Fusion: every unclipped view is moved onto the view nearest the image centre by the shift of the tuber's
cap (see :func:`fuse`); optionally refined by a point-to-plane ICP (a refinement that moves a view more
than 6 mm or fits badly is refused). The views are merged on a 1 mm voxel grid (means: noise averages
out), voxels seen in a single view only are dropped (flying pixels rarely repeat), then outliers.

Traits (belt frame, z up from the belt):
- length, width: extents along the footprint's principal axes, the larger of what is seen (all points
  projected on the belt) and of an ellipsoid fitted to the upper half (the equator is seen edge-on);
- visible height = thickness: the top of the tuber above the belt it rests on;
- volume by symmetric shape completion: the tuber touches the belt (its bottom is at z = 0, its top at
  the visible height H) and is close to centrally symmetric about its centre (footprint centroid, H/2),
  as every ellipsoid is in any orientation; the unseen underside is the seen top reflected through that
  centre: thickness(p) = top(p) + top(2c - p) - H, summed over the footprint (:func:`completed_volume`).
  Chosen over an ellipsoid fit because it keeps the tuber's own bumps and asymmetry in plan view, needs
  no training data (the published network was trained on 3DPotatoTwin, which we do not have), and is
  exact for an ellipsoid lying flat. The ellipsoid of the same length, width and height (pi/6 L W H)
  is the cross-check: a completion far from it means the view or the symmetry assumption failed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from host.cloud import statistical_outlier_removal
from host.conveyor.track import Track

GRID_M = 0.001
MARGIN_CELLS = 5  # empty cells around the footprint's grid (> half the 5 x 5 closing kernel)


@dataclass(frozen=True)
class MeasureOptions:
    min_views: int = 4
    icp: bool = True  # point-to-plane ICP after the cap placement (the caps agree to ~0.5 mm, ICP to ~0.1)
    max_icp_correction_m: float = 0.006
    min_coverage: float = 0.6  # the steep rim near the equator is seen edge-on and rarely measured
    completion_ratio: tuple[float, float] = (0.85, 1.2)
    height_range_m: tuple[float, float] = (0.012, 0.12)
    max_dome_share: float = 0.3


@dataclass
class TuberResult:
    track_id: int
    points: np.ndarray
    colors: np.ndarray
    traits: dict[str, Any]
    quality: dict[str, Any]
    trustworthy: bool
    reasons: list[str] = field(default_factory=list)
    views: int = 0
    reference: Any = None  # the view nearest the image centre (an Observation)
    offset_at: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> belt shift since the first view
    truth: dict[str, Any] | None = None


def _icp_refine(src: np.ndarray, ref, ref_tree_pts: np.ndarray, max_corr: float) -> np.ndarray | None:
    """Translation-and-rotation correction (4x4) of ``src`` onto the reference, None if refused."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    result = o3d.pipelines.registration.registration_icp(
        pc,
        ref,
        0.004,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=15),
    )
    t = np.asarray(result.transformation)
    if result.fitness < 0.5 or np.linalg.norm(t[:3, 3]) > max_corr:
        return None
    return t


def fuse(track: Track, o: MeasureOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(voxel points, their colours, raw aligned points, views used, ICP refinements refused) of a track,
    in the frame of its view nearest the image centre. A view is placed by its own cap (the top tenth
    of the tuber, seen whole from every viewpoint, see track.py): far less drift than integrating the
    belt's frame-to-frame displacement over 20-30 frames; the belt shift is the check on it."""
    views = [obs for obs in track.observations if not obs.touches_border]
    if not views:
        return (
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            (np.zeros((0, 3)), np.zeros((0, 3), np.uint8)),
            0,
            0,
        )
    centre = int(np.argmin([abs(obs.centroid[0]) for obs in views]))
    ref_cap = views[centre].cap
    moved = []
    for obs in views:
        p = obs.points.copy()
        p[:, :2] -= obs.cap - ref_cap
        moved.append((p, obs.colors))
    refused = 0
    if o.icp and len(moved) > 1:
        import open3d as o3d

        ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(moved[centre][0][::3]))
        ref.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.004, max_nn=20))
        for k, (p, c) in enumerate(moved):
            if k == centre:
                continue
            t = _icp_refine(p[::6], ref, moved[centre][0], o.max_icp_correction_m)
            if t is None:
                refused += 1
                continue
            moved[k] = (p @ t[:3, :3].T + t[:3, 3], c)
    pts = np.concatenate([m[0] for m in moved])
    cols = np.concatenate([m[1] for m in moved])
    view_id = np.concatenate([np.full(len(m[0]), k, np.int64) for k, m in enumerate(moved)])
    down_points, down_colors, views_per_voxel = _voxel_merge(pts, cols, view_id)
    keep = views_per_voxel >= min(2, len(moved))
    p, c = down_points[keep], down_colors[keep]
    if len(p) > 50:
        ok = statistical_outlier_removal(p, k=20, std_ratio=2.0)
        p, c = p[ok], c[ok]
        p = surface_mean(p, pts)
    return p, c, (pts, cols), len(moved), refused


def surface_mean(
    points: np.ndarray, raw: np.ndarray, k: int = 64, iterations: int = 2, relax: float = 1.6
) -> np.ndarray:
    """Each point moved along its surface normal to the mean of the raw points (all views) around it.

    A voxel mean, or a plain mean of a point's nearest raw neighbours, does not remove the depth noise:
    the neighbours are picked by 3-D distance from an already noisy point, so they share its error (the
    window along the normal, ~1 mm, is narrower than the noise). Re-centring the window on the new
    estimate (mean shift along the normal) converges on the surface; moving only along the normal keeps
    points from drifting along the skin. Normals from the point cloud itself (3 mm patches).

    Each re-centring removes only about half of the remaining offset (the window is picked around the
    estimate, so it still leans its way): the step is over-relaxed by ``relax``, which reaches in two
    k-d tree queries what four plain steps reached (RMS to a true surface 0.095 mm vs 0.101 mm from
    0.69 mm on a simulated 20-view tuber cap), at half the cost of the costliest step of the measuring."""
    from scipy.spatial import cKDTree

    if len(points) < 24 or len(raw) < k:
        return points
    normal = _normals(points)
    tree = cKDTree(raw)
    out = points.copy()
    for _ in range(iterations):
        _, idx = tree.query(out, k=k, workers=-1)
        # n . (mean of the neighbours - point), without the (N, k, 3) difference array
        along = np.einsum("nkj,nj->n", raw[idx], normal) / k - np.einsum("nj,nj->n", out, normal)
        out += normal * (relax * along)[:, None]
    return out


def _normals(points: np.ndarray, k: int = 24) -> np.ndarray:
    """Unit normal per point: the direction of least spread of its k nearest neighbours (closed form
    per 3x3 covariance, batched)."""
    from scipy.spatial import cKDTree

    _, nb = cKDTree(points).query(points, k=k, workers=-1)
    local = points[nb]
    local -= local.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vecs[:, :, 0]


def _voxel_merge(pts: np.ndarray, cols: np.ndarray, view_id: np.ndarray):
    """Means of points and colours per GRID_M voxel, and how many views saw each voxel (1-D voxel keys:
    a row-wise unique over 3-D cells costs ten times more on a few hundred thousand points)."""
    cells = np.floor((pts - pts.min(axis=0)) / GRID_M).astype(np.int64)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    n = len(counts)
    points = np.stack([np.bincount(inverse, pts[:, i], n) for i in range(3)], 1) / counts[:, None]
    colours = np.stack([np.bincount(inverse, cols[:, i].astype(np.float64), n) for i in range(3)], 1)
    colours = np.clip(np.rint(colours / counts[:, None]), 0, 255).astype(np.uint8)
    pairs = np.unique(inverse * (int(view_id.max()) + 1) + view_id)
    views = np.bincount(pairs // (int(view_id.max()) + 1), minlength=n)
    return points, colours, views


def _top_grid(raw: np.ndarray, support: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(top height grid with NaN holes, measured mask, filled footprint mask, grid origin) on a GRID_M grid.

    The top of a cell is the mean of the raw points of the surface cluster nearest its highest point
    (a plain maximum of noisy points would sit a noise sigma above the surface: +15 ml on a tuber).
    ``support`` (the cleaned voxel cloud) decides which cells are measured."""
    # a margin wider than the closing kernel: the background must stay one connected ring around the
    # tuber, or the flood fill below takes the cut-off corners for holes in the footprint (the +6.8 %
    # volume bias of issue 17: corners filled with rim heights)
    lo = support[:, :2].min(axis=0) - MARGIN_CELLS * GRID_M
    shape = tuple(np.floor((support[:, :2].max(axis=0) - lo) / GRID_M).astype(int) + 2 * MARGIN_CELLS + 1)
    ij = np.floor((raw[:, :2] - lo) / GRID_M).astype(int)
    inside = (ij >= 0).all(axis=1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    ij, z = ij[inside], raw[inside, 2]
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    size = shape[0] * shape[1]
    peak = np.full(size, -np.inf)
    np.maximum.at(peak, flat, z)
    # the top cluster of a cell: its points within a few noise sigma of the top surface; the windows
    # follow the depth noise, measured here as the spread of points within cells (it grows with depth
    # and shrinks with resolution), and are symmetric about the cluster's mean once found
    sigma = 0.001
    near = z >= peak[flat] - 0.003
    for _ in range(3):
        total = np.bincount(flat[near], z[near], size)
        count = np.bincount(flat[near], minlength=size)
        mean = np.where(count > 0, total / np.maximum(count, 1), -np.inf)
        sq = np.bincount(flat[near], z[near] ** 2, size)
        var = sq / np.maximum(count, 1) - np.where(count > 0, mean, 0) ** 2
        spread = np.sqrt(np.clip(var[count >= 4], 0, None))
        if len(spread) > 20:  # cluster std under a 2.5 sigma window is ~0.8 sigma
            sigma = float(np.clip(np.median(spread) / 0.8, 0.0003, 0.006))
        near = np.abs(z - mean[flat]) <= 2.5 * sigma
    sup = np.floor((support[:, :2] - lo) / GRID_M).astype(int)
    supported = np.zeros(shape, bool)
    supported[sup[:, 0], sup[:, 1]] = True
    top = mean.reshape(shape)
    measured = supported & np.isfinite(top)
    closed = cv2.morphologyEx(measured.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    flood = closed.copy()
    mask = np.zeros((shape[0] + 2, shape[1] + 2), np.uint8)
    cv2.floodFill(flood, mask, (0, 0), 1)
    footprint = (closed > 0) | (flood == 0)
    filled = np.where(measured, top, np.nan).astype(np.float32)
    for _ in range(20):  # fill holes from their measured neighbours (mean of the 3x3 ring)
        holes = footprint & np.isnan(filled)
        if not holes.any():
            break
        vals = np.nan_to_num(filled)
        counts = cv2.blur((~np.isnan(filled)).astype(np.float32), (3, 3))
        sums = cv2.blur(vals, (3, 3))
        fill = np.where(counts > 0, sums / np.maximum(counts, 1e-9), np.nan)
        filled[holes] = fill[holes]
    return filled, measured, footprint, lo


def _dome_semi_axes(proj: np.ndarray, z: np.ndarray, height: float) -> tuple[float, float, np.ndarray]:
    """Semi-axes along the footprint's principal axes of the ellipsoid through the upper half, and its
    centre in those axes (0, 0 if the fit fails)."""
    c = height / 2
    up = z > 1.2 * c
    if up.sum() < 50:
        return 0.0, 0.0, np.zeros(2)
    centre = proj[up].mean(axis=0)
    xy = proj[up] - centre
    rhs = 1.0 - ((z[up] - c) / c) ** 2
    coef, *_ = np.linalg.lstsq(xy**2, rhs, rcond=None)
    if np.any(coef <= 0):
        return 0.0, 0.0, centre
    return float(1 / np.sqrt(coef[0])), float(1 / np.sqrt(coef[1])), centre


def extend_to_dome(top, footprint, lo, mean_xy, axes, dome) -> tuple[np.ndarray, np.ndarray, int]:
    """The footprint grown to the fitted dome's outline, with the dome's heights in the added cells.

    The band around the equator is seen edge-on (steep, its pixels dropped as flying or missing), so the
    measured footprint falls short of the true outline by a few mm all round (-4 % volume on the
    simulated belt); the dome fitted to the seen upper half knows where the outline is. Returns (top,
    footprint, cells added); nothing is added when the fit failed."""
    a, b, centre, height = dome
    if a <= 0 or b <= 0:
        return top, footprint, 0
    ii, jj = np.meshgrid(np.arange(top.shape[0]), np.arange(top.shape[1]), indexing="ij")
    xy = np.stack([lo[0] + (ii + 0.5) * GRID_M, lo[1] + (jj + 0.5) * GRID_M], -1) - mean_xy
    u = xy @ axes.T - centre
    r2 = (u[..., 0] / a) ** 2 + (u[..., 1] / b) ** 2
    add = (r2 < 1.0) & ~footprint
    top = top.copy()
    top[add] = height / 2 * (1 + np.sqrt(1 - r2[add]))
    return top, footprint | add, int(add.sum())


def completed_volume(top: np.ndarray, footprint: np.ndarray, height: float) -> float:
    """Volume (m^3) of the solid whose upper surface is ``top`` (GRID_M cells), resting on z = 0 with its
    top at ``height``, completed by central symmetry about its centre (footprint centroid, height / 2):
    the thickness over a cell p is top(p) + top(2c - p) - height. Ellipsoids in any orientation are
    centrally symmetric, so a tilted tuber is completed as well as a flat one."""
    t = np.where(footprint, np.nan_to_num(top, nan=0.0), -np.inf).astype(np.float64)
    rows, cols = np.nonzero(footprint)
    cr, cc = rows.mean(), cols.mean()
    # reflect through the centre with bilinear sampling (the centre is rarely on a cell corner)
    map_r = (2 * cr - np.arange(t.shape[0]))[:, None] * np.ones((1, t.shape[1]))
    map_c = np.ones((t.shape[0], 1)) * (2 * cc - np.arange(t.shape[1]))[None, :]
    finite = np.where(np.isfinite(t), t, -1.0).astype(np.float32)
    mirrored = cv2.remap(
        finite,
        map_c.astype(np.float32),
        map_r.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=-1.0,
    )
    thickness = np.where(footprint, np.clip(finite + mirrored - height, 0, None), 0.0)
    return float(thickness.sum() * GRID_M * GRID_M)


def colour_outliers(colors: np.ndarray, k: float = 5.0, floor: float = 12.0) -> np.ndarray:
    """Points whose chroma is far from the tuber's own (learnt from its points, never a constant): a
    push-pin head, a label. Robust: median and MAD of CIELAB a*, b*."""
    if len(colors) < 20:
        return np.zeros(len(colors), bool)
    lab = cv2.cvtColor(np.asarray(colors, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB).reshape(-1, 3)
    ab = lab[:, 1:].astype(np.float32)
    med = np.median(ab, axis=0)
    dist = np.linalg.norm(ab - med, axis=1)
    mad = float(np.median(dist)) + 1.0
    return dist > k * mad + floor


def traits_of(points: np.ndarray, raw: np.ndarray, raw_colors: np.ndarray | None = None) -> dict[str, Any]:
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    proj = xy @ vt.T
    lo, hi = np.percentile(proj, [0.2, 99.8], axis=0)
    seen_length, seen_width = (hi - lo).tolist()
    if raw_colors is not None:  # a pin head stands 4 mm proud of the skin: not part of the tuber's height
        raw = raw[~colour_outliers(raw_colors)]
    top, measured, footprint, lo = _top_grid(raw, points)
    # the top: the 97th percentile of the top grid, corrected for a dome (on an ellipsoid the top 3 % of
    # the footprint lies within 0.75 % of the height of the apex); a push-pin head (~95 mm^2, 4 mm
    # proud) or a soil crumb on the apex covers less than 3 % and does not lift it
    # (on the top grid averaged over 7 x 7 mm: a single cell is a few noisy points, and the upper
    # percentile of noise is biased upwards; the apex of a tuber is flat at that scale)
    known = np.isfinite(top)
    weight = cv2.blur(known.astype(np.float32), (7, 7))
    smooth = cv2.blur(np.where(known, top, 0).astype(np.float32), (7, 7)) / np.maximum(weight, 1e-6)
    inner = footprint & (weight > 0.6)
    height = float(np.percentile(smooth[inner if inner.any() else footprint], 97.0)) / (1.0 - 0.03 / 4.0)
    # the outline at the equator is seen edge-on (steep, dropped as flying pixels): take length and width
    # from the dome's curvature too, an ellipsoid (x/a)^2 + (y/b)^2 + ((z - H/2) / (H/2))^2 = 1 fitted to
    # the upper half, and keep the larger of fitted and seen extents
    fit_a, fit_b, dome_centre = _dome_semi_axes(proj, points[:, 2], height)
    length, width = max(seen_length, 2 * fit_a), max(seen_width, 2 * fit_b)
    grown, whole, added = extend_to_dome(
        top, footprint, lo, points[:, :2].mean(axis=0), vt, (fit_a, fit_b, dome_centre, height)
    )
    volume = completed_volume(grown, whole, height)
    ellipsoid = float(np.pi / 6 * length * width * height)
    coverage = float(measured[footprint].mean())
    angle = float(np.degrees(np.arctan2(vt[0, 1], vt[0, 0])) % 180.0)
    return {
        "length_mm": round(length * 1000, 2),
        "width_mm": round(width * 1000, 2),
        "visible_height_mm": round(height * 1000, 2),
        "thickness_mm": round(height * 1000, 2),
        "volume_ml": round(volume * 1e6, 2),
        "volume_ellipsoid_ml": round(ellipsoid * 1e6, 2),
        "footprint_area_mm2": round(float(whole.sum()) * 1e6 * GRID_M * GRID_M, 1),
        "footprint_from_dome_mm2": round(added * 1e6 * GRID_M * GRID_M, 1),
        "top_coverage": round(coverage, 3),
        "seen_length_mm": round(seen_length * 1000, 2),
        "seen_width_mm": round(seen_width * 1000, 2),
        "major_axis_deg": round(angle, 1),
        "centroid_belt_m": points.mean(axis=0).round(5).tolist(),
    }


def measure_track(track: Track, o: MeasureOptions = MeasureOptions()) -> TuberResult:
    points, colors, raw, views, refused = fuse(track, o)
    checks: dict[str, Any] = {}
    reasons: list[str] = []

    def check(name: str, ok: bool, value: Any, limit: str) -> None:
        checks[name] = {"ok": bool(ok), "value": value, "limit": limit}
        if not ok:
            reasons.append(f"{name} = {value} ({limit})")

    check("views", views >= o.min_views, views, f">= {o.min_views} unclipped views")
    if len(points) < 200:
        check("points", False, int(len(points)), ">= 200 fused points")
        return TuberResult(track.id, points, colors, {}, checks, False, reasons, views)
    traits = traits_of(points, raw[0], raw[1])
    check(
        "top_coverage",
        traits["top_coverage"] >= o.min_coverage,
        traits["top_coverage"],
        f">= {o.min_coverage}",
    )
    ratio = traits["volume_ml"] / max(traits["volume_ellipsoid_ml"], 1e-9)
    lo, hi = o.completion_ratio
    check("completion_vs_ellipsoid", lo <= ratio <= hi, round(ratio, 3), f"{lo}..{hi}")
    from_dome = traits["footprint_from_dome_mm2"] / max(traits["footprint_area_mm2"], 1e-9)
    check(
        "footprint_from_dome",
        from_dome <= o.max_dome_share,
        round(from_dome, 3),
        f"<= {o.max_dome_share} of the footprint extrapolated from the dome fit (else the volume rests on "
        "an outline that was not seen)",
    )
    h = traits["visible_height_mm"] / 1000
    check(
        "height",
        o.height_range_m[0] <= h <= o.height_range_m[1],
        traits["visible_height_mm"],
        f"{o.height_range_m[0] * 1000:g}..{o.height_range_m[1] * 1000:g} mm",
    )
    split = any(obs.split_from_group for obs in track.observations)
    checks["touching_neighbour"] = {"ok": True, "value": split, "limit": "information"}
    checks["icp_refused"] = {
        "ok": refused <= max(1, views // 3),
        "value": refused,
        "limit": "<= a third of the views",
    }
    if not checks["icp_refused"]["ok"]:
        reasons.append(f"icp_refused = {refused} of {views} views")
    traits["views"] = views
    traits["frames_seen"] = len(track.observations)
    return TuberResult(track.id, points, colors, traits, checks, not reasons, reasons, views)
