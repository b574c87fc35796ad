"""One stem's diameter from its points (``measure_stem``, steps 1-6 of the package doc)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import structlog
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError
from host.cloud import rotation_between, statistical_outlier_removal
from host.stage import stage
from host.stems.circles import (
    arc_coverage_deg,
    circle_radius_sigma,
    fit_circle_taubin,
    refine_circle_along_rays,
    refine_circle_lm,
)
from host.stems.geometry import axis_from_normals, local_pca, otsu_threshold

log = structlog.get_logger()


DEFAULT_BAND_M = (0.05, 0.10)
# a band measures a stem between these heights above the ground (a field rig's camera sits < 2 m up),
# and spans at least two of the fit's 5 mm slices so a widened one can be told from the rest
BAND_LIMITS_M = (0.0, 2.0)
MIN_BAND_WIDTH_M = 0.01
# The stem's silhouette across the view is a second estimate of its diameter, independent of the
# circle: the points' 2-98 percentile width drops ~4 % and stereo loses the grazing edges, so on the
# tuning seeds (bench/robustness/stems.py) diameter ~ 1.11 x width - 0.8 mm, residual std 0.75 mm.
SILHOUETTE_GAIN = 1.11
SILHOUETTE_OFFSET_M = -0.0008
SILHOUETTE_SIGMA_M = 0.00075
# The circle's covariance treats every stereo point as independent; SGBM blocks correlate ~5x5 pixels,
# so its standard error is inflated by 5 (sqrt of 25) before the two estimates are weighted.
FIT_SIGMA_INFLATION = 5.0


def checked_band(band_m) -> tuple[float, float]:
    """The measuring band (low, high) in metres above the ground, refused in one line unless both are
    finite numbers in ``BAND_LIMITS_M`` with high at least ``MIN_BAND_WIDTH_M`` above low."""
    values = list(band_m) if isinstance(band_m, (list, tuple)) else [band_m]
    if len(values) != 2 or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in values
    ):
        raise ValueError(f"stem band {band_m!r}: want two finite heights in metres (low, high)")
    low, high = float(values[0]), float(values[1])
    if not BAND_LIMITS_M[0] <= low < high <= BAND_LIMITS_M[1] or high - low < MIN_BAND_WIDTH_M:
        raise ValueError(
            f"stem band {low:g}-{high:g} m: want {BAND_LIMITS_M[0]:g} <= low < high <= {BAND_LIMITS_M[1]:g} m"
            f" above the ground, at least {MIN_BAND_WIDTH_M:g} m wide"
        )
    return low, high


@dataclass
class StemFit:
    label: str
    diameter_m: float  # final: circle refined along the viewing rays
    diameter_geometric_m: float  # the geometric-distance LM circle before that refinement
    rms_residual_m: float  # geometric RMS of the kept points about the final circle
    arc_coverage_deg: float
    band_points: int
    points_in: int
    points_kept: int
    axis: list[float]  # unit, in the cloud's frame, pointing away from the ground
    centre_m: list[float]  # axis point at the middle of the band, cloud frame
    cylindricity_threshold: float
    dropped_slices: int
    seconds: float
    apparent_diameter_m: float = float("nan")  # silhouette width across the view, independent of the fit
    diameter_fit_m: float = float("nan")  # the circle alone (ray-refined)
    diameter_silhouette_m: float = float("nan")  # the silhouette alone, bias-corrected
    diameter_sigma_m: float = float("nan")  # standard error of diameter_m
    pixels_across: float = float("nan")  # image pixels across the stem
    column_persistence: float = 1.0  # share of the window's height slices holding the stem's column
    lean_deg: float = 0.0
    trustworthy: bool = True
    reasons: list[str] = field(default_factory=list)
    quality: dict = field(default_factory=dict)
    section: dict = field(default_factory=dict, repr=False)  # 2-D points and circle, for the picture

    def row(self) -> dict:
        data = asdict(self)
        data.pop("section")
        data.pop("quality")
        data["reasons"] = "; ".join(self.reasons)
        data["axis"] = " ".join(f"{v:.5f}" for v in self.axis)
        data["centre_m"] = " ".join(f"{v:.5f}" for v in self.centre_m)
        return data


def _voxel_grid(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(voxel centroids, voxel index of every point, points per voxel)."""
    cells = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.zeros((len(counts), 3))
    np.add.at(centroids, inverse, points)
    return centroids / counts[:, None], inverse, counts


def _pixel_pitch(points: np.ndarray, sample: int = 20_000) -> float:
    """Median distance between neighbouring points: one stereo point per pixel, so this is the size
    of a pixel on the stem (z / f) without knowing the camera. A contiguous chunk keeps the image's
    neighbourhoods (the cloud comes row by row)."""
    chunk = points[:sample]
    if len(chunk) < 2:
        return float("nan")
    distances, _ = cKDTree(chunk).query(chunk, k=2, workers=2)
    return float(np.median(distances[:, 1]))


def _apparent_radius(points: np.ndarray) -> float:
    """Rough radius: half the width the camera (at the origin) sees across the cloud's long direction,
    the median over 5 mm slices so that a leaf widening a few slices does not count."""
    centroid = points.mean(axis=0)
    centred = points - centroid
    _, _, vt = np.linalg.svd(centred[:: max(1, len(points) // 4000)], full_matrices=False)
    along = centred @ vt[0]
    across_direction = np.cross(vt[0], centroid)
    across = centred @ (across_direction / np.linalg.norm(across_direction))
    slices = np.floor((along - along.min()) / 0.005).astype(int)
    widths = []
    for index in np.unique(slices):
        values = across[slices == index]
        if len(values) >= 10:
            low, high = np.percentile(values, [2, 98])
            widths.append(high - low)
    if not widths:
        low, high = np.percentile(across, [2, 98])
        widths = [high - low]
    return max(float(np.median(widths)) / 2, 1e-3)


def measure_stem(
    points: np.ndarray,
    ground_normal: np.ndarray,
    ground_d: float,
    band_m: tuple[float, float] = DEFAULT_BAND_M,
    k: int = 150,
    label: str = "stem",
    min_band_points: int = 30,
    max_points: int = 30_000,
) -> StemFit:
    """Diameter of one stem from its points (metres) and the ground plane n.x + d = 0 (n up)."""
    with stage("stems/fit", stem=label) as timer:
        points = np.asarray(points, dtype=np.float64)
        ground_normal = np.asarray(ground_normal, dtype=np.float64)
        ground_normal = ground_normal / np.linalg.norm(ground_normal)
        if len(points) < min_band_points:
            raise ReconstructionError(f"{label}: only {len(points)} points")
        plane = (ground_normal, ground_d)
        near, pitch = _points_near_band(points, plane, band_m, label, min_band_points, max_points)
        # isolated noise and the far tails of the depth error first: voxel thinning would otherwise give
        # a lone outlier the weight of a voxel full of surface points
        near = near[statistical_outlier_removal(near, k=8, std_ratio=2.0)]
        radius_guess = _apparent_radius(near)
        near, voxel_of, thinned = _solid_voxels(near, radius_guess, label, min_band_points)
        axis, normals, threshold = _stem_axis(thinned, ground_normal, k, min_band_points)
        band, section_points = _band_section(
            near, voxel_of, normals, axis, plane, band_m, label, min_band_points
        )
        rotation = rotation_between(axis, [0.0, 0.0, 1.0])
        rotated = section_points @ rotation.T
        xy, z, bad_slices = _drop_widened_slices(rotated[:, :2], rotated[:, 2], min_band_points)
        circle, geometric_radius, inliers = _section_circle(xy, radius_guess, label)
        cx, cy, radius = circle
        residuals = np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - radius
        radius_sigma = circle_radius_sigma(xy[inliers], circle) if inliers.sum() > 3 else float("inf")
        rms = float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else float("nan")
        coverage = arc_coverage_deg(xy[inliers], (cx, cy))
        if coverage < 45:
            raise ReconstructionError(
                f"{label}: the fitted points cover only {coverage:.0f} degrees of the circle"
            )
        centre = rotation.T @ np.array([cx, cy, float(np.median(z))])
        diameter, silhouette, sigma = _weighted_diameter(radius, radius_sigma, radius_guess)
    fit = StemFit(
        label=label,
        diameter_m=diameter,
        diameter_geometric_m=2 * geometric_radius,
        rms_residual_m=rms,
        arc_coverage_deg=coverage,
        band_points=int(len(band)),
        points_in=int(len(points)),
        points_kept=int(inliers.sum()),
        axis=axis.tolist(),
        centre_m=centre.tolist(),
        cylindricity_threshold=threshold,
        dropped_slices=len(bad_slices),
        seconds=timer.elapsed(),
        apparent_diameter_m=2 * radius_guess,
        diameter_fit_m=2 * radius,
        diameter_silhouette_m=silhouette,
        diameter_sigma_m=sigma,
        pixels_across=float(silhouette / pitch) if pitch > 0 else float("nan"),
        section={
            "points_2d": xy - [cx, cy],
            "center": [0.0, 0.0],
            "radius": radius,
            "label": f"{label}: {diameter * 1000:.1f} mm (circle {2000 * radius:.1f}), rms {rms * 1000:.2f} mm",
        },
    )
    log.info(
        "stem fitted",
        stem=label,
        diameter_mm=round(fit.diameter_m * 1000, 2),
        rms_mm=round(rms * 1000, 3),
        arc_deg=fit.arc_coverage_deg,
        points=fit.points_kept,
        seconds=round(fit.seconds, 3),
    )
    return fit


def _points_near_band(
    points: np.ndarray,
    plane: tuple[np.ndarray, float],
    band_m: tuple[float, float],
    label: str,
    min_band_points: int,
    max_points: int,
) -> tuple[np.ndarray, float]:
    """The points within half a band of the band (the axis and the filter need some stem above and
    below it), at most ``max_points``, and the pixel pitch on the stem."""
    normal, d = plane
    height = points @ normal + d
    margin = 0.5 * (band_m[1] - band_m[0])
    near = points[(height >= band_m[0] - margin) & (height <= band_m[1] + margin)]
    if len(near) < min_band_points:
        raise ReconstructionError(f"{label}: {len(near)} points near the {band_m} m band")
    pitch = _pixel_pitch(near)
    if len(near) > max_points:
        # a 2048 px camera puts 50k+ points on a thick stem; the fit gains nothing past a few tens of
        # thousands, the time per stem does
        near = near[np.random.default_rng(0).choice(len(near), max_points, replace=False)]
    return near, pitch


def _solid_voxels(
    near: np.ndarray, radius_guess: float, label: str, min_band_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-thin to a quarter of the apparent radius and drop near-empty voxels (stray points left
    between them). Returns (kept points, voxel of each, voxel centroids)."""
    voxel = float(np.clip(radius_guess / 4, 4e-4, 2.5e-3))
    thinned, voxel_of, counts = _voxel_grid(near, voxel)
    solid = counts >= max(2, 0.05 * float(np.median(counts)))
    if solid.sum() < min_band_points:
        raise ReconstructionError(f"{label}: {int(solid.sum())} solid voxels near the band")
    renumber = np.cumsum(solid) - 1
    keep_points = solid[voxel_of]
    return near[keep_points], renumber[voxel_of[keep_points]], thinned[solid]


def _stem_axis(
    thinned: np.ndarray, ground_normal: np.ndarray, k: int, min_band_points: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """(axis pointing away from the ground, voxel normals, Otsu's cylindricity threshold)."""
    _, normals, cylindricity = local_pca(thinned, k)
    threshold = otsu_threshold(cylindricity)
    keep = cylindricity >= threshold
    if keep.sum() < min_band_points:  # an almost uniform histogram: nothing to split off
        keep = np.ones(len(thinned), bool)
    # stems stand roughly upright: start from the ground normal and re-estimate the axis from the
    # normals that are nearly orthogonal to it (leaf blades and collar tops face along the axis and
    # would otherwise tilt the least-squares direction)
    axis = ground_normal.copy()
    for _ in range(4):
        surface = keep & (np.abs(normals @ axis) < 0.35)
        if surface.sum() < min_band_points // 3:
            break
        axis = axis_from_normals(normals[surface])
        if axis @ ground_normal < 0:
            axis = -axis
    return axis, normals, threshold


def _band_section(
    near: np.ndarray,
    voxel_of: np.ndarray,
    normals: np.ndarray,
    axis: np.ndarray,
    plane: tuple[np.ndarray, float],
    band_m: tuple[float, float],
    label: str,
    min_band_points: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(band points, section points): every point inherits the features of its voxel; the section is
    made of the band points whose normals are orthogonal to the axis (leaf blades and collar tops face
    along it), at most 8000."""
    on_surface = (np.abs(normals @ axis) < 0.5)[voxel_of]
    near_height = near @ plane[0] + plane[1]
    in_band = (near_height >= band_m[0]) & (near_height <= band_m[1])
    band = near[in_band]
    section_points = near[in_band & on_surface]
    if len(section_points) < min_band_points:
        raise ReconstructionError(f"{label}: {len(section_points)} surface points in the {band_m} m band")
    if len(section_points) > 8000:  # plenty for the circle; the LM passes cost per point
        section_points = section_points[
            np.random.default_rng(1).choice(len(section_points), 8000, replace=False)
        ]
    return band, section_points


def _drop_widened_slices(
    xy: np.ndarray, z: np.ndarray, min_band_points: int
) -> tuple[np.ndarray, np.ndarray, list]:
    """A collar or a leaf base widens a few 5 mm slices of the band: fit every slice on its own and
    keep the slices whose radius agrees with the median slice. Returns (xy, z, dropped slices)."""
    slice_index = np.floor((z - z.min()) / 0.005).astype(int)
    slice_radius = {}
    for index in np.unique(slice_index):
        members = slice_index == index
        if members.sum() >= 20:
            try:
                slice_radius[index] = refine_circle_lm(xy[members], fit_circle_taubin(xy[members]))[0][2]
            except (ReconstructionError, np.linalg.LinAlgError):
                continue
    if len(slice_radius) < 3:
        return xy, z, []
    median_radius = float(np.median(list(slice_radius.values())))
    tolerance = max(0.15 * median_radius, 0.001)
    bad_slices = [i for i, r in slice_radius.items() if abs(r - median_radius) > tolerance]
    kept = ~np.isin(slice_index, bad_slices)
    if bad_slices and kept.sum() >= min_band_points:
        return xy[kept], z[kept], bad_slices
    return xy, z, []


def _section_circle(
    xy: np.ndarray, radius_guess: float, label: str
) -> tuple[tuple[float, float, float], float, np.ndarray]:
    """The section's circle: Taubin, LM on geometric distances, then LM along the viewing rays (the
    camera is at the origin of the section plane). Returns (circle, geometric radius, inlier mask)."""
    (cx, cy, radius), _residuals, weights = refine_circle_lm(xy, fit_circle_taubin(xy))
    geometric_radius = radius
    if not 0.25 * radius_guess < radius < 4 * radius_guess:
        raise ReconstructionError(
            f"{label}: circle of {2000 * radius:.1f} mm for a stem that looks "
            f"{2000 * radius_guess:.1f} mm wide"
        )
    (ray_cx, ray_cy, ray_radius), _, ray_weights = refine_circle_along_rays(xy, (cx, cy, radius))
    if abs(ray_radius - radius) <= 0.25 * radius:
        cx, cy, radius = ray_cx, ray_cy, ray_radius
    else:  # the ray model ran off (a few silhouette rays can dominate it): keep the geometric circle
        log.warning(
            "ray refinement rejected",
            stem=label,
            geometric_mm=round(2000 * radius, 2),
            ray_mm=round(2000 * ray_radius, 2),
        )
        ray_weights = weights
    return (cx, cy, radius), geometric_radius, ray_weights > 0


def _weighted_diameter(radius: float, radius_sigma: float, radius_guess: float) -> tuple[float, float, float]:
    """The circle and the silhouette, weighted by their standard errors: on a thin stem the depth noise
    is a third of the radius and the silhouette carries the diameter, on a thick one the circle does.
    Returns (diameter, silhouette diameter, standard error)."""
    fit_sigma = max(FIT_SIGMA_INFLATION * 2 * radius_sigma, 1e-6)
    silhouette = SILHOUETTE_GAIN * 2 * radius_guess + SILHOUETTE_OFFSET_M
    weights = np.array([fit_sigma**-2, SILHOUETTE_SIGMA_M**-2])
    diameter = float(np.dot(weights, [2 * radius, silhouette]) / weights.sum())
    return diameter, silhouette, float(weights.sum() ** -0.5)
