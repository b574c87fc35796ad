"""Every stem of a stereo cloud (``measure_stems_in_cloud``), its self-checks and its products."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.stem_finder import (
    CAMERA_UP,
    colour_outliers,
    fit_ground_geometric,
    ground_basis,
    stem_candidates,
    stem_colour_model,
)
from host.stems.fit import DEFAULT_BAND_M, StemFit, measure_stem

log = structlog.get_logger()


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


def column_reach_m(points: np.ndarray, normal: np.ndarray) -> float:
    """Width across the ground of a column's points: twice the 98th percentile of their horizontal
    distance from its centre line (the few farthest points, a stray leaf tip, do not count)."""
    if len(points) < 3:
        return 0.0
    uv = (points @ ground_basis(normal).T)[:, :2]
    return float(2 * np.percentile(np.linalg.norm(uv - np.median(uv, axis=0), axis=1), 98))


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
                    # how far across the failed column reaches: two stems side by side that formed one
                    # column both lie inside it, and both are unmeasured
                    "width_m": column_reach_m(points[members], normal),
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
