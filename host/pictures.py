"""Pictures of the calibration, stereo and stem products (every product gets a PNG)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def disparity_false_colour(
    disparity: np.ndarray,
    valid: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """BGR turbo false-colour image of a disparity map; invalid pixels black."""
    disparity = np.asarray(disparity, dtype=np.float32)
    if valid is None:
        valid = np.isfinite(disparity) & (disparity > 0)
    if not valid.any():
        return np.zeros(disparity.shape + (3,), np.uint8)
    values = disparity[valid]
    low = float(np.percentile(values, 1)) if vmin is None else vmin
    high = float(np.percentile(values, 99)) if vmax is None else vmax
    scaled = np.clip((disparity - low) / max(high - low, 1e-6), 0, 1)
    colour = cv2.applyColorMap((np.nan_to_num(scaled) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    colour[~valid] = 0
    return colour


def save_disparity_picture(
    path: str | Path,
    disparity: np.ndarray,
    valid: np.ndarray | None = None,
    left_image: np.ndarray | None = None,
) -> Path:
    """False-colour disparity PNG, with the rectified left image beside it when given."""
    path = Path(path)
    picture = disparity_false_colour(disparity, valid)
    if left_image is not None:
        left = left_image if left_image.ndim == 3 else cv2.cvtColor(left_image, cv2.COLOR_GRAY2BGR)
        picture = np.hstack([left[: picture.shape[0], : picture.shape[1]], picture])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), picture)
    return path


def save_calibration_picture(
    calibration: dict, path: str | Path, sample_pair: tuple[np.ndarray, np.ndarray] | None = None
) -> Path:
    """Bar chart of per-view RMS errors; for a stereo pair also a rectified sample with epipolar lines."""
    plt = _pyplot()
    path = Path(path)
    per_view = calibration["per_view_rms_px"]
    names = list(per_view)
    stereo = "baseline_m" in calibration
    rows = 2 if stereo and sample_pair is not None else 1
    figure, axes = plt.subplots(rows, 1, figsize=(10, 4 * rows), squeeze=False)
    chart = axes[0, 0]
    positions = np.arange(len(names))
    if stereo:
        errors = np.array([per_view[n] for n in names])
        chart.bar(positions - 0.2, errors[:, 0], 0.4, label="left")
        chart.bar(positions + 0.2, errors[:, 1], 0.4, label="right")
        chart.legend()
        title = (
            f"stereo RMS {calibration['rms_px']:.3f} px, baseline {calibration['baseline_m'] * 1000:.2f} mm,"
            f" {calibration['views_used']} pairs, {len(calibration['rejected_views'])} rejected"
        )
    else:
        chart.bar(positions, [per_view[n] for n in names])
        title = (
            f"RMS {calibration['rms_px']:.3f} px, {calibration['views_used']} views,"
            f" {len(calibration['rejected_views'])} rejected"
        )
    chart.set_xticks(positions, names, rotation=45, ha="right", fontsize=7)
    chart.set_ylabel("reprojection RMS [px]")
    chart.set_title(title)
    if rows == 2:
        from host.calibration import rectification_maps

        left_x, left_y, right_x, right_y = rectification_maps(calibration)
        left = cv2.remap(sample_pair[0], left_x, left_y, cv2.INTER_LINEAR)
        right = cv2.remap(sample_pair[1], right_x, right_y, cv2.INTER_LINEAR)
        both = np.hstack([left, right])
        if both.ndim == 2:
            both = cv2.cvtColor(both, cv2.COLOR_GRAY2BGR)
        for y in range(0, both.shape[0], max(both.shape[0] // 16, 1)):
            cv2.line(both, (0, y), (both.shape[1] - 1, y), (0, 255, 0), 1)
        axes[1, 0].imshow(cv2.cvtColor(both, cv2.COLOR_BGR2RGB))
        axes[1, 0].set_title("rectified sample pair: rows should match")
        axes[1, 0].axis("off")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def save_stem_sections_picture(path: str | Path, sections: list[dict]) -> Path:
    """One panel per stem: band points in the axis-normal plane and the fitted circle.

    Each section is a dict with ``points_2d`` (N, 2, metres), ``center`` (2,), ``radius``, ``label``.
    """
    plt = _pyplot()
    path = Path(path)
    count = max(len(sections), 1)
    columns = min(count, 4)
    rows = (count + columns - 1) // columns
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.2 * rows), squeeze=False)
    for axis in axes.ravel():
        axis.axis("off")
    angles = np.linspace(0, 2 * np.pi, 200)
    for axis, section in zip(axes.ravel(), sections, strict=False):
        axis.axis("on")
        points = np.asarray(section["points_2d"]) * 1000.0
        center = np.asarray(section["center"]) * 1000.0
        radius = section["radius"] * 1000.0
        axis.plot(points[:, 0], points[:, 1], ".", markersize=2, color="tab:blue")
        axis.plot(center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles), color="tab:red")
        axis.set_aspect("equal")
        axis.set_title(section.get("label", ""), fontsize=8)
        axis.set_xlabel("mm", fontsize=7)
        axis.tick_params(labelsize=6)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path
