"""Stem diameter from a field stereo rig: stem points -> filtered surface -> axis -> circle in a band.

Per stem (``measure_stem``):

1. Local shape: for every point, PCA over its k nearest neighbours (kd-tree) gives eigenvalues
   l1 >= l2 >= l3 and a normal (the l3 eigenvector). Cylindricity (l1 - l2) / (l1 - l3) is high where
   the neighbourhood is stretched along a stem and low on leaves (flat, round patches) and noise.
   Isolated noise goes first (statistical outlier removal, then near-empty voxels); the cloud is
   voxel-thinned to a quarter of the stem's apparent radius and k = 150, so that a neighbourhood
   spans the stem's visible width whatever the diameter.
2. Otsu's threshold on the cylindricity histogram splits stem surface from leaf collars, leaves and
   noise; the points above it estimate the axis. (The section does not use the cut: it also takes
   away the front of a stem, whose patches look flatter than its silhouettes, and leaves one arc on
   each side.)
3. Axis: the direction most orthogonal to the surface normals, i.e. the eigenvector of the smallest
   eigenvalue of sum(n n^T) (least squares), iterated from the ground normal over the normals nearly
   orthogonal to the current axis; oriented to point away from the ground.
4. Rodrigues rotation of the axis onto z; the points whose height above the ground plane lies in the
   band (default 5-10 cm) form the section.
5. Circle in the axis-normal plane: algebraic start (Taubin, SVD form), then Levenberg-Marquardt on
   the geometric distances with Tukey weights (points far outside, such as a collar, get none);
   slices of the band whose points sit well outside the circle (a collar, a leaf base) are dropped and
   the circle refitted. A last Levenberg-Marquardt pass measures the error along each viewing ray,
   where stereo errs: geometric distances take that error as isotropic and read the diameter
   0.4-1.4 mm small at 0.38 m (both the geometric and the final diameter are reported).
6. Diameter with its quality: RMS residual of the kept points, arc coverage (degrees of the circle
   that carry points; a stereo camera sees at most ~180), points used.

``measure_stems_in_cloud`` runs this on a stereo cloud: geometry (``host.stem_finder``) finds the ground
plane and the upright columns above it whatever their colour; colour is only a hint learnt per stem.
Every stem carries its self-checks (``stem_quality``: arc coverage, residual, diameter against its
silhouette width, points used, column persistence) and ``trustworthy: false`` with the reasons when
one fails; a column that cannot be fitted is a failed stem in ``failures``, never a crashed pair.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError
from host.cloud import (
    rotation_between,
    statistical_outlier_removal,
)
from host.runs import file_safe
from host.stem_finder import (
    CAMERA_UP,
    colour_outliers,
    fit_ground_geometric,
    ground_basis,
    stem_candidates,
    stem_colour_model,
)

log = structlog.get_logger()

DEFAULT_BAND_M = (0.05, 0.10)
# The stem's silhouette across the view is a second estimate of its diameter, independent of the
# circle: the points' 2-98 percentile width drops ~4 % and stereo loses the grazing edges, so on the
# tuning seeds (bench/robustness/stems.py) diameter ~ 1.11 x width - 0.8 mm, residual std 0.75 mm.
SILHOUETTE_GAIN = 1.11
SILHOUETTE_OFFSET_M = -0.0008
SILHOUETTE_SIGMA_M = 0.00075
# The circle's covariance treats every stereo point as independent; SGBM blocks correlate ~5x5 pixels,
# so its standard error is inflated by 5 (sqrt of 25) before the two estimates are weighted.
FIT_SIGMA_INFLATION = 5.0


# ----------------------------------------------------------------------------------- local geometry
def local_pca(points: np.ndarray, k: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point (eigenvalues (N, 3) descending, normals (N, 3), cylindricity (N,)) over k neighbours."""
    k = int(min(k, len(points)))
    if k < 4:
        raise ReconstructionError(f"stem: {len(points)} points are too few for local PCA")
    _, neighbours = cKDTree(points).query(points, k=k, workers=2)
    patches = points[neighbours]  # (N, k, 3)
    centred = patches - patches.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", centred, centred) / k
    values, vectors = np.linalg.eigh(covariance)  # ascending
    values = np.clip(values[:, ::-1], 0, None)
    normals = vectors[:, :, 0]
    spread = values[:, 0] - values[:, 2]
    cylindricity = np.where(spread > 0, (values[:, 0] - values[:, 1]) / np.maximum(spread, 1e-30), 0.0)
    return values, normals, cylindricity


def otsu_threshold(values: np.ndarray, bins: int = 128) -> float:
    """Otsu's threshold of a 1-D sample: the cut that maximises the between-class variance."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    # a (nearly) constant sample has nothing to split, and numpy refuses bins narrower than the
    # float spacing ("Too many bins for data range"), so a degenerate cluster gets its minimum
    if values.size == 0 or np.ptp(values) <= 1e-9 * max(1.0, float(np.abs(values).max())):
        return float(values.min()) if values.size else 0.0
    counts, edges = np.histogram(values, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    weight_low = np.cumsum(counts)
    weight_high = weight_low[-1] - weight_low
    sum_low = np.cumsum(counts * centres)
    mean_low = sum_low / np.maximum(weight_low, 1)
    mean_high = (sum_low[-1] - sum_low) / np.maximum(weight_high, 1)
    between = weight_low * weight_high * (mean_low - mean_high) ** 2
    return float(edges[int(np.argmax(between[:-1])) + 1])


def axis_from_normals(normals: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Unit direction most orthogonal to the normals: smallest eigenvector of sum w n n^T."""
    weights = np.ones(len(normals)) if weights is None else weights
    scatter = np.einsum("n,ni,nj->ij", weights, normals, normals)
    _, vectors = np.linalg.eigh(scatter)
    return vectors[:, 0]


# ------------------------------------------------------------------------------------- circle fits
def fit_circle_kasa(xy: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) circle: least squares of x^2 + y^2 + D x + E y + F = 0."""
    if len(xy) < 3:
        raise ReconstructionError(f"circle fit: {len(xy)} points, need 3")
    x, y = xy[:, 0], xy[:, 1]
    design = np.column_stack([x, y, np.ones_like(x)])
    (d, e, f), *_ = np.linalg.lstsq(design, -(x**2 + y**2), rcond=None)
    cx, cy = -d / 2, -e / 2
    return float(cx), float(cy), float(np.sqrt(max(cx**2 + cy**2 - f, 0.0)))


def fit_circle_taubin(xy: np.ndarray) -> tuple[float, float, float]:
    """Taubin's algebraic circle fit (SVD form): nearly unbiased on short arcs, unlike Kasa's."""
    if len(xy) < 3:
        raise ReconstructionError(f"circle fit: {len(xy)} points, need 3")
    centroid = xy.mean(axis=0)
    x, y = (xy - centroid).T
    z = x**2 + y**2
    z_mean = z.mean()
    if z_mean <= 0:
        raise ReconstructionError("circle fit: all points coincide")
    z0 = (z - z_mean) / (2 * np.sqrt(z_mean))
    _, _, vt = np.linalg.svd(np.column_stack([z0, x, y]), full_matrices=False)
    a = vt[2]
    a0 = a[0] / (2 * np.sqrt(z_mean))
    if abs(a0) < 1e-15:
        raise ReconstructionError("circle fit: points lie on a line")
    a3 = -z_mean * a0
    cx, cy = -a[1] / (2 * a0), -a[2] / (2 * a0)
    radius = np.sqrt(a[1] ** 2 + a[2] ** 2 - 4 * a0 * a3) / (2 * abs(a0))
    return float(cx + centroid[0]), float(cy + centroid[1]), float(radius)


def _tukey_weights(residuals: np.ndarray) -> np.ndarray:
    scale = max(1.4826 * float(np.median(np.abs(residuals - np.median(residuals)))), 1e-5)
    u = residuals / (4.685 * scale)
    return np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)


def _levenberg_marquardt(model, params: np.ndarray, iterations: int, robust: bool):
    """Damped Gauss-Newton on ``model(params) -> (residuals, jacobian)``, reweighted (Tukey) each step."""
    damping = 1e-3
    residuals, jacobian = model(params)
    weights = _tukey_weights(residuals) if robust else np.ones_like(residuals)
    for _ in range(iterations):
        weighted = jacobian * weights[:, None]
        normal = jacobian.T @ weighted
        gradient = weighted.T @ residuals
        cost = float(np.sum(weights * residuals**2))
        step = np.zeros_like(params)
        improved = False
        for _ in range(10):
            step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), -gradient)
            trial_residuals, trial_jacobian = model(params + step)
            if np.sum(weights * trial_residuals**2) < cost:
                params, residuals, jacobian = params + step, trial_residuals, trial_jacobian
                damping = max(damping / 10, 1e-9)
                improved = True
                break
            damping *= 10
        if robust:
            weights = _tukey_weights(residuals)
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    return params, residuals, weights


def refine_circle_lm(
    xy: np.ndarray, start: tuple[float, float, float], iterations: int = 50, robust: bool = True
) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on geometric distances |p - c| - r, with Tukey biweights when ``robust``
    (scale from the residuals' MAD). Returns ((cx, cy, r), residuals, weights)."""

    def model(p):
        offset = xy - p[:2]
        distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
        jacobian = np.column_stack([-offset[:, 0] / distance, -offset[:, 1] / distance, -np.ones(len(xy))])
        return distance - p[2], jacobian

    params, residuals, weights = _levenberg_marquardt(model, np.array(start, float), iterations, robust)
    return (float(params[0]), float(params[1]), float(abs(params[2]))), residuals, weights


def refine_circle_along_rays(
    xy: np.ndarray, start: tuple[float, float, float], iterations: int = 50, robust: bool = True
) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the error along each point's viewing ray, the direction in which stereo
    errs (the camera sits at the origin of the section plane): residual = |q| - s, s the range at which
    the ray through q meets the circle. Geometric distances treat that error as isotropic and pull the
    radius low by ~sigma^2/R (0.2-0.7 mm at 0.38 m with a 38 mm baseline). Returns as ``refine_circle_lm``."""
    ranges = np.hypot(xy[:, 0], xy[:, 1])
    rays = xy / np.maximum(ranges, 1e-12)[:, None]

    def model(p):
        centre, radius = p[:2], p[2]
        along = rays @ centre
        root = np.sqrt(np.maximum(along**2 - centre @ centre + radius**2, 0.0))
        hit_range = along - root
        # near the silhouette the range changes infinitely fast with the circle; a floor on the
        # root keeps those few rays from swamping the normal equations
        steep = np.maximum(root, 0.1 * abs(radius))
        d_centre = rays - (along[:, None] * rays - centre) / steep[:, None]
        jacobian = -np.column_stack([d_centre, -radius / steep])
        return ranges - hit_range, jacobian

    params, residuals, weights = _levenberg_marquardt(model, np.array(start, float), iterations, robust)
    return (float(params[0]), float(params[1]), float(abs(params[2]))), residuals, weights


def circle_radius_sigma(xy: np.ndarray, circle: tuple[float, float, float]) -> float:
    """Standard error of a fitted circle's radius from the Gauss-Newton covariance s^2 (J^T J)^-1 of
    the geometric distances (as if every point were independent; stereo points are not, see
    ``FIT_SIGMA_INFLATION``)."""
    cx, cy, radius = circle
    offset = xy - [cx, cy]
    distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
    jacobian = np.column_stack([-offset / distance[:, None], -np.ones(len(xy))])
    residuals = distance - radius
    if len(xy) <= 3:
        return float("inf")
    variance = float(residuals @ residuals) / (len(xy) - 3)
    try:
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(covariance[2, 2], 0.0)))


def arc_coverage_deg(
    xy: np.ndarray, center: tuple[float, float], bin_deg: float = 10.0, min_points: int = 2
) -> float:
    """Degrees of the circle that carry points (10-degree sectors with at least ``min_points``)."""
    angles = np.degrees(np.arctan2(xy[:, 1] - center[1], xy[:, 0] - center[0])) % 360
    counts = np.bincount((angles // bin_deg).astype(int), minlength=int(360 / bin_deg))
    return float((counts >= min_points).sum() * bin_deg)


# ------------------------------------------------------------------------------------------ per stem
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
    started = time.perf_counter()
    points = np.asarray(points, dtype=np.float64)
    ground_normal = np.asarray(ground_normal, dtype=np.float64)
    ground_normal = ground_normal / np.linalg.norm(ground_normal)
    if len(points) < min_band_points:
        raise ReconstructionError(f"{label}: only {len(points)} points")
    # keep a margin around the band: the axis and the filter need some stem above and below it
    height = points @ ground_normal + ground_d
    margin = 0.5 * (band_m[1] - band_m[0])
    near = points[(height >= band_m[0] - margin) & (height <= band_m[1] + margin)]
    if len(near) < min_band_points:
        raise ReconstructionError(f"{label}: {len(near)} points near the {band_m} m band")
    pitch = _pixel_pitch(near)
    if len(near) > max_points:
        # a 2048 px camera puts 50k+ points on a thick stem; the fit gains nothing past a few tens of
        # thousands, the time per stem does
        near = near[np.random.default_rng(0).choice(len(near), max_points, replace=False)]
    # isolated noise and the far tails of the depth error first: voxel thinning would otherwise give
    # a lone outlier the weight of a voxel full of surface points
    near = near[statistical_outlier_removal(near, k=8, std_ratio=2.0)]
    radius_guess = _apparent_radius(near)
    voxel = float(np.clip(radius_guess / 4, 4e-4, 2.5e-3))
    thinned, voxel_of, counts = _voxel_grid(near, voxel)
    solid = counts >= max(2, 0.05 * float(np.median(counts)))  # stray points left between voxels
    if solid.sum() < min_band_points:
        raise ReconstructionError(f"{label}: {int(solid.sum())} solid voxels near the band")
    renumber = np.cumsum(solid) - 1
    keep_points = solid[voxel_of]
    near, voxel_of = near[keep_points], renumber[voxel_of[keep_points]]
    thinned = thinned[solid]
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
    rotation = rotation_between(axis, [0.0, 0.0, 1.0])

    # every point inherits the features of its voxel; the section is made of the band points whose
    # normals are orthogonal to the axis (leaf blades and collar tops face along it)
    on_surface = (np.abs(normals @ axis) < 0.5)[voxel_of]
    near_height = near @ ground_normal + ground_d
    in_band = (near_height >= band_m[0]) & (near_height <= band_m[1])
    band = near[in_band]
    section_points = near[in_band & on_surface]
    if len(section_points) < min_band_points:
        raise ReconstructionError(f"{label}: {len(section_points)} surface points in the {band_m} m band")
    if len(section_points) > 8000:  # plenty for the circle; the LM passes cost per point
        section_points = section_points[
            np.random.default_rng(1).choice(len(section_points), 8000, replace=False)
        ]
    rotated = section_points @ rotation.T
    xy, z = rotated[:, :2], rotated[:, 2]
    # a collar or a leaf base widens a few 5 mm slices of the band: fit every slice on its own and
    # keep the slices whose radius agrees with the median slice, then fit them together
    slice_index = np.floor((z - z.min()) / 0.005).astype(int)
    slice_radius = {}
    for index in np.unique(slice_index):
        members = slice_index == index
        if members.sum() >= 20:
            try:
                slice_radius[index] = refine_circle_lm(xy[members], fit_circle_taubin(xy[members]))[0][2]
            except (ReconstructionError, np.linalg.LinAlgError):
                continue
    bad_slices = []
    if len(slice_radius) >= 3:
        median_radius = float(np.median(list(slice_radius.values())))
        tolerance = max(0.15 * median_radius, 0.001)
        bad_slices = [i for i, r in slice_radius.items() if abs(r - median_radius) > tolerance]
        kept = ~np.isin(slice_index, bad_slices)
        if bad_slices and kept.sum() >= min_band_points:
            xy, z = xy[kept], z[kept]
        else:
            bad_slices = []
    (cx, cy, radius), residuals, weights = refine_circle_lm(xy, fit_circle_taubin(xy))
    geometric_radius = radius
    if not 0.25 * radius_guess < radius < 4 * radius_guess:
        raise ReconstructionError(
            f"{label}: circle of {2000 * radius:.1f} mm for a stem that looks "
            f"{2000 * radius_guess:.1f} mm wide"
        )
    # last, the error model of stereo: the camera is at the origin of the section plane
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
    residuals = np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - radius
    inliers = ray_weights > 0
    radius_sigma = circle_radius_sigma(xy[inliers], (cx, cy, radius)) if inliers.sum() > 3 else float("inf")
    rms = float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else float("nan")
    coverage = arc_coverage_deg(xy[inliers], (cx, cy))
    if coverage < 45:
        raise ReconstructionError(
            f"{label}: the fitted points cover only {coverage:.0f} degrees of the circle"
        )
    centre = rotation.T @ np.array([cx, cy, float(np.median(z))])
    # the circle and the silhouette, weighted by their standard errors: on a thin stem the depth noise
    # is a third of the radius and the silhouette carries the diameter, on a thick one the circle does
    fit_sigma = max(FIT_SIGMA_INFLATION * 2 * radius_sigma, 1e-6)
    silhouette = SILHOUETTE_GAIN * 2 * radius_guess + SILHOUETTE_OFFSET_M
    weights = np.array([fit_sigma**-2, SILHOUETTE_SIGMA_M**-2])
    diameter = float(np.dot(weights, [2 * radius, silhouette]) / weights.sum())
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
        seconds=time.perf_counter() - started,
        apparent_diameter_m=2 * radius_guess,
        diameter_fit_m=2 * radius,
        diameter_silhouette_m=silhouette,
        diameter_sigma_m=float(weights.sum() ** -0.5),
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


# --------------------------------------------------------------------------- synthetic validation
def _ray_cylinder(
    rays: np.ndarray, point: np.ndarray, direction: np.ndarray, radius: float, along: tuple[float, float]
) -> np.ndarray:
    """Distance t along unit rays from the origin to the first hit of a finite cylinder (inf = miss)."""
    w = -point
    ray_perp = rays - np.outer(rays @ direction, direction)
    w_perp = w - (w @ direction) * direction
    a = np.einsum("ij,ij->i", ray_perp, ray_perp)
    b = 2 * ray_perp @ w_perp
    c = w_perp @ w_perp - radius**2
    disc = b**2 - 4 * a * c
    t = np.full(len(rays), np.inf)
    hit = disc >= 0
    t_hit = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    s = (t_hit[:, None] * rays[hit] - point) @ direction
    t_hit[(s < along[0]) | (s > along[1]) | (t_hit <= 0)] = np.inf
    t[hit] = t_hit
    return t


def synthetic_stem_scan(
    diameter_m: float,
    rng: np.random.Generator,
    *,
    distance_m: float = 0.38,
    focal_px: float = 1000.0,
    baseline_m: float = 0.038,
    disparity_noise_px: float = 0.25,
    camera_height_m: float = 0.16,
    attachment: str | None = "random",
    tilt_max_deg: float = 5.0,
    outlier_fraction: float = 0.02,
) -> dict:
    """A stem as a stereo camera sees it: rays through a pixel grid hit a (tilted) cylinder, only the
    front half is seen, depth gets the stereo error sigma_z = z^2 / (f B) * sigma_d, and a leaf or a
    collar may sit in or near the measuring band. Camera frame (x right, y down, z forward); ground
    plane y = camera_height_m, i.e. n = (0, -1, 0), d = camera_height_m.

    Returns {points, ground_normal, ground_d, diameter_m, attachment, axis}."""
    radius = diameter_m / 2
    tilt = np.radians(rng.uniform(0, tilt_max_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    up = np.array([0.0, -1.0, 0.0])
    direction = np.array([np.sin(tilt) * np.cos(azimuth), -np.cos(tilt), np.sin(tilt) * np.sin(azimuth)])
    base = np.array([rng.uniform(-0.05, 0.05), camera_height_m, distance_m + rng.uniform(-0.02, 0.02)])
    # pixels covering the stem from 1 cm to 14 cm above the ground
    heights = np.array([0.01, 0.14])
    ends = base + heights[:, None] * direction / (direction @ up)
    u_range = focal_px * (
        np.array([ends[:, 0].min() - 2.5 * radius, ends[:, 0].max() + 2.5 * radius]) / distance_m
    )
    v_range = focal_px * np.sort(ends[:, 1]) / ends[:, 2].mean()
    us, vs = np.meshgrid(
        np.arange(np.floor(u_range[0]), np.ceil(u_range[1])),
        np.arange(np.floor(v_range[0]), np.ceil(v_range[1])),
    )
    rays = np.column_stack([us.ravel() / focal_px, vs.ravel() / focal_px, np.ones(us.size)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    t = _ray_cylinder(rays, base, direction, radius, (0.0, 0.2))
    kinds = np.zeros(len(rays), int)
    kind = attachment
    if attachment == "random":
        kind = rng.choice(["leaf", "collar", "none"], p=[0.4, 0.4, 0.2])
    if kind == "collar":
        collar_radius = radius + rng.uniform(0.003, 0.006)
        centre = rng.uniform(0.04, 0.11)
        height = rng.uniform(0.005, 0.009)
        t_collar = _ray_cylinder(
            rays, base, direction, collar_radius, (centre - height / 2, centre + height / 2)
        )
        closer = t_collar < t
        t[closer], kinds[closer] = t_collar[closer], 1
    points = rays[np.isfinite(t)] * t[np.isfinite(t), None]
    kinds = kinds[np.isfinite(t)]
    if kind == "leaf":
        # a flat elliptic blade leaving the stem towards the camera side, sampled at pixel density
        along = rng.uniform(0.04, 0.11)
        heading = rng.uniform(-2.4, -0.7)  # radians around the stem, -pi/2 = straight at the camera
        out = np.array([np.cos(heading), 0.0, np.sin(heading)])
        out -= (out @ direction) * direction
        out /= np.linalg.norm(out)
        elevation = np.radians(rng.uniform(10, 35))
        length_dir = np.cos(elevation) * out + np.sin(elevation) * direction
        width_dir = np.cross(length_dir, direction)
        width_dir /= np.linalg.norm(width_dir)
        half_length, half_width = rng.uniform(0.02, 0.035), rng.uniform(0.006, 0.01)
        step = distance_m / focal_px
        a, b = np.meshgrid(np.arange(-1, 1, step / half_length), np.arange(-1, 1, step / half_width))
        inside = (a**2 + b**2) <= 1
        attach = base + along * direction + radius * out
        leaf = (
            attach
            + ((a[inside] + 1) * half_length)[:, None] * length_dir
            + (b[inside] * half_width)[:, None] * width_dir
        )
        points = np.vstack([points, leaf])
        kinds = np.concatenate([kinds, np.full(len(leaf), 2)])
    # stereo depth error along each ray
    depth = points[:, 2]
    sigma = depth**2 / (focal_px * baseline_m) * disparity_noise_px
    points = points * ((depth + rng.normal(0, 1, len(depth)) * sigma) / depth)[:, None]
    outliers = int(outlier_fraction * len(points))
    if outliers:
        centre = points.mean(axis=0)
        noise = centre + rng.normal(0, 3 * radius + 0.005, (outliers, 3))
        points = np.vstack([points, noise])
        kinds = np.concatenate([kinds, np.full(outliers, 3)])
    return {
        "points": points,
        "kinds": kinds,
        "ground_normal": up,
        "ground_d": camera_height_m,
        "diameter_m": diameter_m,
        "attachment": kind,
        "axis": direction,
    }


# ------------------------------------------------------------------------------- a whole stereo cloud
@dataclass(frozen=True)
class StemChecks:
    """Limits of the per-stem self-checks; a stem failing one is reported with ``trustworthy: false``.
    A stereo camera sees at most ~180 degrees of a stem; fewer than ~90 leave the radius poorly held.
    The apparent width is the stem's silhouette across the view, an estimate of the diameter that does
    not depend on the circle fit (a fit on a flat patch reads a 20 mm stem as 85 mm; its silhouette
    does not)."""

    min_arc_deg: float = 90.0
    max_rms_fraction: float = 0.12  # RMS residual / radius
    min_rms_floor_m: float = 0.0013  # stereo depth noise at 0.4 m is ~1 mm: residuals below pass
    # the circle and the silhouette (``SILHOUETTE_GAIN``) must agree: the circle may exceed it by this + 4 %
    max_over_silhouette_m: float = 0.002
    max_under_silhouette_m: float = 0.003
    max_relative_disagreement: float = 0.25  # of the silhouette diameter (1.5x that below it)
    diameter_range_m: tuple[float, float] = (0.003, 0.15)
    min_points: int = 150
    # SGBM's 5-7 px block fattens an object by up to half a block on each side; across fewer pixels
    # than this that is over a quarter of the stem, and circle and silhouette widen together
    min_pixels_across: float = 24.0
    min_persistence: float = 0.6  # share of the window's slices in which the column is present


def _rounded(limit):
    return [round(float(v), 3) for v in limit] if isinstance(limit, list) else round(float(limit), 3)


def stem_quality(fit: StemFit, checks: StemChecks = StemChecks()) -> tuple[dict, list[str]]:
    """Per-stem self-checks: {check: {value, limit, passed}} and the reasons of the failed ones."""
    radius = fit.diameter_m / 2
    rms_limit = max(checks.min_rms_floor_m, checks.max_rms_fraction * radius)
    slack = 0.04 * fit.diameter_fit_m
    excess = fit.diameter_fit_m - fit.diameter_silhouette_m
    # on a thin stem a few millimetres of disagreement is a large share of it: cap the limits by it
    relative = checks.max_relative_disagreement * max(fit.diameter_silhouette_m, 0.0)
    over_limit = min(checks.max_over_silhouette_m + slack, relative)
    under_limit = min(checks.max_under_silhouette_m + slack, 1.5 * relative)
    figures = {
        "arc_coverage_deg": (
            fit.arc_coverage_deg,
            checks.min_arc_deg,
            fit.arc_coverage_deg >= checks.min_arc_deg,
        ),
        "rms_residual_mm": (1000 * fit.rms_residual_m, 1000 * rms_limit, fit.rms_residual_m <= rms_limit),
        "circle_minus_silhouette_mm": (
            1000 * excess,
            [-1000 * under_limit, 1000 * over_limit],
            -under_limit <= excess <= over_limit,
        ),
        "diameter_mm": (
            1000 * fit.diameter_m,
            [1000 * v for v in checks.diameter_range_m],
            checks.diameter_range_m[0] <= fit.diameter_m <= checks.diameter_range_m[1],
        ),
        "points_used": (fit.points_kept, checks.min_points, fit.points_kept >= checks.min_points),
        "pixels_across": (
            fit.pixels_across,
            checks.min_pixels_across,
            bool(fit.pixels_across >= checks.min_pixels_across),
        ),
        "column_persistence": (
            fit.column_persistence,
            checks.min_persistence,
            fit.column_persistence >= checks.min_persistence,
        ),
    }
    quality = {
        name: {"value": round(float(value), 4), "limit": _rounded(limit), "passed": bool(passed)}
        for name, (value, limit, passed) in figures.items()
    }
    reasons = [
        f"{name} {quality[name]['value']} outside {quality[name]['limit']}"
        for name, (_, _, passed) in figures.items()
        if not passed
    ]
    return quality, reasons


@dataclass
class StemScan:
    fits: list[StemFit]
    ground_normal: np.ndarray
    ground_d: float
    failures: list[dict]  # columns that did not give a diameter, each a failed stem with its reason
    point_labels: np.ndarray | None = None  # per cloud point: -2 other, -1 ground, k = fits[k] / failure

    @property
    def trustworthy(self) -> bool:
        return not self.failures and all(f.trustworthy for f in self.fits)


def fit_ground(
    points: np.ndarray, up_hint=None, threshold_m: float = 0.006, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """Ground plane n.x + d = 0 from geometry alone (the largest ground-like plane), n towards the camera."""
    normal, d, inliers = fit_ground_geometric(
        points, up_hint or CAMERA_UP, threshold_m=threshold_m, seed=seed
    )
    log.info("ground plane", inliers=int(inliers.sum()), of=len(points), camera_height_m=round(float(d), 4))
    return normal, d, inliers


def _drop_other_colours(colors: np.ndarray | None, members: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Colour as a hint only: learn the stem's colour from its column core (Lab), drop the members
    far from it (a green leaf on a brown stem); never more than a third, never when the core is thin."""
    if colors is None or core.sum() < 50:
        return members
    local = colors[members]
    outliers = colour_outliers(local, stem_colour_model(local, core))
    if outliers.mean() > 0.33:  # the model is not the stem's colour (lighting, a mixed column)
        return members
    return members[~outliers]


def _column_core(points: np.ndarray, normal: np.ndarray, width_m: float) -> np.ndarray:
    """Points within a third of the column's width of its centre line (the stem itself, not a leaf)."""
    uv = (points @ ground_basis(normal).T)[:, :2]
    height = points @ normal
    design = np.column_stack([height, np.ones(len(height))])
    coef, *_ = np.linalg.lstsq(design, uv, rcond=None)
    offset = np.linalg.norm(uv - design @ coef, axis=1)
    return offset <= max(width_m / 3, 0.002)


def measure_stems_in_cloud(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    band_m: tuple[float, float] = DEFAULT_BAND_M,
    cluster_radius_m: float = 0.004,
    min_cluster_points: int = 400,
    progress: bool = False,
    checks: StemChecks = StemChecks(),
    colour_hint: bool = True,
) -> StemScan:
    """Every stem in a stereo cloud (camera frame, metres) by geometry: ground plane, upright columns
    above it (``host.stem_finder``), one fit per column with its self-checks. Colours, when given, are
    only a hint learnt per stem. A column that cannot be fitted is a failed stem, never an exception."""
    from tqdm import tqdm

    points = np.asarray(points, dtype=np.float64)
    normal, d, ground = fit_ground(points)
    margin = 0.5 * (band_m[1] - band_m[0])
    window = (max(0.015, band_m[0] - margin), band_m[1] + margin)
    candidates, unexplained = stem_candidates(points, normal, d, window, cluster_radius_m, min_cluster_points)
    labels = np.full(len(points), -2, np.int64)
    labels[ground] = -1
    fits, failures = [], []
    for number, (members, column) in enumerate(tqdm(candidates, desc="stems", disable=not progress)):
        label = f"stem{number}"
        labels[members] = number
        try:
            if colour_hint and colors is not None:
                members = _drop_other_colours(
                    colors, members, _column_core(points[members], normal, column.width_m)
                )
            fit = measure_stem(points[members], normal, d, band_m, label=label)
        except (ReconstructionError, np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            failures.append(
                {
                    "label": label,
                    "points": int(len(members)),
                    "reason": str(exc),
                    "trustworthy": False,
                    "centre_m": points[members].mean(axis=0).tolist(),
                }
            )
            continue
        fit.column_persistence = column.persistence
        fit.lean_deg = column.lean_deg
        fit.quality, fit.reasons = stem_quality(fit, checks)
        fit.trustworthy = not fit.reasons
        if fit.reasons:
            log.warning("stem not trustworthy", stem=label, reasons=fit.reasons)
        fits.append(fit)
    for number, structure in enumerate(unexplained, start=len(candidates)):
        failures.append({"label": f"stem{number}", **structure, "trustworthy": False})
    # left to right in the image, as a person reads the picture
    fits.sort(key=lambda f: f.centre_m[0] / max(f.centre_m[2], 1e-6))
    return StemScan(fits, normal, d, failures, labels)


STEM_CSV_FIELDS = (
    "label",
    "diameter_m",
    "diameter_geometric_m",
    "rms_residual_m",
    "arc_coverage_deg",
    "band_points",
    "points_kept",
    "points_in",
    "axis",
    "centre_m",
    "cylindricity_threshold",
    "dropped_slices",
    "seconds",
)


def write_stems_csv(path: str | Path, rows: list[dict]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(rows[0].keys()) if rows else list(STEM_CSV_FIELDS)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


def save_stem_products(
    scan: StemScan, out_dir: Path, stem_prefix: str, extra: dict | None = None
) -> list[dict]:
    """Rows for stems.csv and one section PNG per fitted stem."""
    from host.pictures import save_stem_sections_picture

    rows = []
    for fit in scan.fits:
        picture = save_stem_sections_picture(
            out_dir / f"{stem_prefix}_{fit.label}_section.png", [fit.section]
        )
        rows.append({**(extra or {}), **fit.row(), "picture": picture.name})
    return rows


# ------------------------------------------------------------------------------------ recorded runs
def _save_class_overlay(path: Path, left_bgr: np.ndarray, pixels: np.ndarray, scan: StemScan) -> Path:
    """The left image with what the geometry found tinted: ground blue, trustworthy stems red, stems
    that failed a check (or the fit) orange."""
    overlay = left_bgr.copy()
    labels = scan.point_labels if scan.point_labels is not None else np.full(len(pixels), -2)
    untrusted = {int(f.label.removeprefix("stem")) for f in scan.fits if not f.trustworthy}
    untrusted |= {int(f["label"].removeprefix("stem")) for f in scan.failures}
    rows, cols = pixels[:, 0], pixels[:, 1]
    overlay[rows[labels == -1], cols[labels == -1]] = (255, 0, 0)
    stem = labels >= 0
    bad = stem & np.isin(labels, sorted(untrusted))
    overlay[rows[stem & ~bad], cols[stem & ~bad]] = (0, 0, 255)
    overlay[rows[bad], cols[bad]] = (0, 165, 255)
    cv2.imwrite(str(path), cv2.addWeighted(left_bgr, 0.5, overlay, 0.5, 0))
    return path


def process_stems_run(
    run_dir: Path,
    calibration: dict | None = None,
    *,
    band_m: tuple[float, float] = DEFAULT_BAND_M,
    match_depth_range_m: tuple[float, float] | None = None,
) -> dict:
    """Stem diameters of every left/right pair of a recorded run: stereo (checked, unfilled disparity:
    filled pixels are guesses and have no place in a diameter), then ``measure_stems_in_cloud``.
    Writes ``products/stems.csv`` (one row per stem and pair), ``stems_<trigger>_<stem>_section.png``,
    ``stems_<trigger>_classes.png`` (ground and stems found on the left image) and ``stems.json``.
    A stem that fails its fit or a self-check is listed with ``trustworthy: false`` and the reason."""
    from tqdm import tqdm

    from host.runs import load_run
    from host.stereo import _geometry_from_metadata, _stereo_pairs, match_range_for, reconstruct_pair

    run = load_run(run_dir)
    pairs = _stereo_pairs(run.frames)
    if not pairs:
        raise ReconstructionError(f"{run_dir}: no left/right frame pairs to measure stems in")
    products = run.products
    rows, failures = [], []
    for left_meta, right_meta in tqdm(pairs, desc="stem pairs", unit="pair"):
        left, right = run.image(left_meta), run.image(right_meta)
        if left.ndim == 3:
            left, right = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
        geometry = (
            {"calibration": calibration}
            if calibration is not None
            else _geometry_from_metadata(left_meta, run.path)
        )
        stereo = reconstruct_pair(
            left,
            right,
            **geometry,
            use_filled=False,
            match_depth_range_m=match_range_for(left_meta, match_depth_range_m),
            depth_range_m=None,
        )
        trigger = left_meta.get("trigger_id", len(rows))
        try:
            scan = measure_stems_in_cloud(stereo.points, stereo.colors, band_m)
        except ReconstructionError as exc:
            failures.append({"trigger_id": trigger, "reason": str(exc)})
            log.warning("no stems measured", trigger_id=trigger, reason=str(exc))
            continue
        name = f"stems_{file_safe(trigger)}"
        _save_class_overlay(products / f"{name}_classes.png", stereo.rectified_left, stereo.pixels, scan)
        new_rows = save_stem_products(
            scan,
            products,
            name,
            {"trigger_id": trigger, "step": left_meta.get("step"), "left": left_meta.get("file")},
        )
        _add_truth(new_rows, scan, left_meta)
        rows += new_rows
        failures += [{"trigger_id": trigger, **f} for f in scan.failures]
    csv_path = write_stems_csv(products / "stems.csv", rows)
    summary = {
        "stems_csv": csv_path.name,
        "stems": len(rows),
        "pairs": len(pairs),
        "band_m": list(band_m),
        "failures": failures,
        "diameters_mm": [round(r["diameter_m"] * 1000, 2) for r in rows],
        "untrustworthy": sum(1 for r in rows if not r["trustworthy"]),
        "trustworthy": bool(rows) and not failures and all(r["trustworthy"] for r in rows),
    }
    errors = [r["truth_error_m"] for r in rows if r.get("truth_error_m") is not None]
    if any("truth_diameter_m" in r for r in rows):  # simulated runs carry the stems' true diameters
        summary["truth_check"] = {
            "matched": len(errors),
            "unmatched": sum(1 for r in rows if r.get("truth_diameter_m") is None),
            "mae_mm": round(1000 * float(np.mean(np.abs(errors))), 3) if errors else None,
            "rmse_mm": round(1000 * float(np.sqrt(np.mean(np.square(errors)))), 3) if errors else None,
        }
    (products / "stems.json").write_text(json.dumps(summary, indent=2, default=str))
    log.info("stems run processed", run=str(run_dir), stems=len(rows), pairs=len(pairs))
    return summary


def main_stems(argv: list[str]) -> int:
    """``python -m host stems RUN_DIR``: stem diameters of a recorded field-stereo run."""
    from host.cli_types import finite_float

    parser = argparse.ArgumentParser(prog="python -m host stems", description=main_stems.__doc__)
    parser.add_argument("run_dir", help="recorded run folder with left/right pairs")
    parser.add_argument("--calibration", help="stereo calibration JSON (else the frames' own geometry)")
    parser.add_argument(
        "--band",
        type=finite_float(-10.0, 10.0, unit="m"),
        nargs=2,
        default=DEFAULT_BAND_M,
        metavar=("LOW", "HIGH"),
        help="measuring band, metres above the ground (default 0.05 0.10)",
    )
    parser.add_argument(
        "--match-depth",
        type=finite_float(0.0, 1e4, low_open=True, unit="m"),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="depth range of interest in metres (sets the disparity search)",
    )
    args = parser.parse_args(argv)
    calibration = None
    if args.calibration:
        from host.calibration import load_calibration

        calibration = load_calibration(args.calibration)
    summary = process_stems_run(
        Path(args.run_dir),
        calibration,
        band_m=tuple(args.band),
        match_depth_range_m=tuple(args.match_depth) if args.match_depth else None,
    )
    print(
        f"{summary['stems']} stems from {summary['pairs']} pairs: {summary['diameters_mm']} mm"
        f" -> {Path(args.run_dir) / 'products' / 'stems.csv'}"
    )
    return 0


# ------------------------------------------------------------------------ simulated-rig validation
def render_stems_pair(
    seed: int = 0,
    baseline_m: float = 0.038,
    noise_seeds: tuple[int, int] = (1, 2),
    size: tuple[int, int] | None = None,
    focal_px: float | None = None,
    scene_params: dict | None = None,
) -> dict:
    """A rectified left/right pair (BGR) of the simulated stems scene from its default viewpoint (its
    default 1280x720 camera unless ``size``/``focal_px`` are given), the right camera ``baseline_m`` to
    the right; with the intrinsics, pose and ground truth. ``scene_params`` go to ``make_scene``
    (e.g. ``{"varied": True}``)."""
    from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene

    scene = make_scene("stems", seed, **(scene_params or {}))
    camera, world_to_cam = default_camera_for("stems")
    if size is not None or focal_px is not None:
        width, height = size or (camera.width, camera.height)
        camera = PinholeCamera.from_fov(width, height, focal_px or camera.fx)
    right_to_cam = np.array(world_to_cam, dtype=float).copy()
    right_to_cam[0, 3] -= baseline_m  # x_right = x_left - B: same orientation, shifted along +x
    left = scene.render(camera, world_to_cam, outputs=("color",), noise_seed=noise_seeds[0]).color
    right = scene.render(camera, right_to_cam, outputs=("color",), noise_seed=noise_seeds[1]).color
    return {
        "left": cv2.cvtColor(np.asarray(left), cv2.COLOR_RGB2BGR),
        "right": cv2.cvtColor(np.asarray(right), cv2.COLOR_RGB2BGR),
        "intrinsics": camera.to_dict(),
        "world_to_cam": np.asarray(world_to_cam, float),
        "baseline_m": baseline_m,
        "truth": scene.ground_truth(),
    }


def stereo_of_pair(pair: dict, match_depth_range_m: tuple[float, float] = (0.25, 0.8)):
    """``host.stereo.reconstruct_pair`` on a ``render_stems_pair`` result (unfilled disparity)."""
    from host.stereo import reconstruct_pair

    intrinsics = pair["intrinsics"]
    return reconstruct_pair(
        pair["left"],
        pair["right"],
        focal_px=intrinsics["fx"],
        baseline_m=pair["baseline_m"],
        cx=intrinsics["cx"],
        cy=intrinsics["cy"],
        match_depth_range_m=match_depth_range_m,
        use_filled=False,
    )


def _add_truth(rows: list[dict], scan: Any, left_meta: dict) -> None:
    """On simulated frames: each fitted stem's true diameter and the error (rows gain two columns)."""
    truth = (left_meta.get("ground_truth") or {}).get("stems")
    pose = (left_meta.get("camera_pose") or {}).get("world_to_cam")
    if not truth or pose is None:
        return
    matches = match_to_truth([f.centre_m for f in scan.fits], truth, np.asarray(pose, dtype=float))
    for row, fit, match in zip(rows, scan.fits, matches, strict=True):
        row["truth_diameter_m"] = None if match is None else match["diameter_m"]
        row["truth_error_m"] = None if match is None else fit.diameter_m - match["diameter_m"]


def match_to_truth(
    centres_m: list, truth_stems: list[dict], world_to_cam: np.ndarray, max_distance_m: float = 0.01
) -> list[dict | None]:
    """For each fitted axis point (camera frame) the truth stem whose axis passes nearest (or None)."""
    rotation, translation = world_to_cam[:3, :3], world_to_cam[:3, 3]
    matches = []
    for centre in centres_m:
        best, best_distance = None, max_distance_m
        for stem in truth_stems:
            point = rotation @ np.asarray(stem["axis_point_m"]) + translation
            direction = rotation @ np.asarray(stem["axis_direction"])
            distance = float(np.linalg.norm(np.cross(np.asarray(centre) - point, direction)))
            if distance < best_distance:
                best, best_distance = stem, distance
        matches.append(best)
    return matches
