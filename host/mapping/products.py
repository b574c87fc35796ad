"""Mapping products: trajectory (TUM), map PLY, OctoMap ``.bt``, per-plant and per-fruit CSV, a picture of
the row (top view over side view, plants and fruit marked) and ``summary.json``."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

PX_M = 0.005  # picture scale: 5 mm per pixel


def write_tum(path: Path, times: np.ndarray, poses: np.ndarray) -> None:
    """``t tx ty tz qx qy qz qw`` per line (camera -> map), the TUM RGB-D benchmark format."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = ["# timestamp tx ty tz qx qy qz qw (camera to map)"]
    for t, p, qi in zip(times, poses, q, strict=True):
        lines.append(f"{t:.6f} " + " ".join(f"{v:.6f}" for v in (*p[:3, 3], *qi)))
    path.write_text("\n".join(lines) + "\n")


def write_ply(path: Path, pts: np.ndarray, cols: np.ndarray) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(cols.astype(np.float64) / 255.0)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"{path}: could not write the map PLY")


def write_csv(path: Path, rows: list[dict[str, Any]], header: list[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header)
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _canvas(pts, cols, axes, lo, hi):
    import cv2

    size = np.ceil((hi - lo) / PX_M).astype(int) + 1
    img = np.full((size[1], size[0], 3), 255, np.uint8)
    uv = np.floor((pts[:, axes] - lo) / PX_M).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])
    order = np.argsort(pts[ok][:, 3 - sum(axes)])  # draw far to near along the hidden axis
    uv, c = uv[ok][order], cols[ok][order]
    img[size[1] - 1 - uv[:, 1], uv[:, 0]] = c[:, ::-1]
    return cv2, img, size


def row_picture(path: Path, pts: np.ndarray, cols: np.ndarray, plants: list, fruits: list) -> None:
    """Top view (x along, y across) above a side view (x along, z up) of the row."""
    if not len(pts):
        raise ValueError("no points to draw")
    lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
    cv2, top, size_t = _canvas(pts, cols, [0, 1], lo[[0, 1]], hi[[0, 1]])
    _, side, size_s = _canvas(pts, cols, [0, 2], lo[[0, 2]], hi[[0, 2]])

    def px(v, lo_v, size, axis_y):
        return int((v[0] - lo_v[0]) / PX_M), int(size[1] - 1 - (v[axis_y] - lo_v[1]) / PX_M)

    for p in plants:
        colour = (0, 140, 0) if p.trustworthy else (0, 0, 200)
        cv2.circle(top, px(p.stem_xy, lo[[0, 1]], size_t, 1), 6, colour, 2)
        if p.height_m is not None:
            x, y = px((p.stem_xy[0], p.height_m), lo[[0, 2]], size_s, 1)
            cv2.line(side, (x - 25, y), (x + 25, y), colour, 2)
            cv2.putText(side, f"P{p.id} {p.height_m:.2f}m", (x - 30, max(y - 8, 12)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, colour, 1)  # fmt: skip
    for f in fruits:
        colour = (200, 0, 200) if f.trustworthy else (0, 160, 255)
        r = max(int(f.radius_m / PX_M), 2)
        cv2.circle(top, px(f.centre[[0, 1]], lo[[0, 1]], size_t, 1), r + 2, colour, 1)
        cv2.circle(side, px(f.centre[[0, 2]], lo[[0, 2]], size_s, 1), r + 2, colour, 1)
    bar = np.full((24, top.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, f"{len(plants)} plants (green circle / bar: height), {len(fruits)} fruit (magenta; orange:"
                " not trustworthy); top view above, side view below, 5 mm/px", (4, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)  # fmt: skip
    gap = np.full((6, top.shape[1], 3), 128, np.uint8)
    if not cv2.imwrite(str(path), np.vstack([bar, top, gap, side])):
        raise OSError(f"{path}: could not write the picture")


def passes_picture(path: Path, check: dict[str, Any]) -> bool:
    """The stems' offsets between the two passes along the row (outbound - return, the stems' thickness
    taken out): across (top) and along (bottom), before the cross-pass tie (red) and after it (green);
    hollow: a pair off the passes' smooth disagreement. False (nothing drawn) without offsets."""
    import cv2

    before, after = check.get("offsets_before") or [], check.get("offsets_after") or []
    if not before:
        return False
    pts = np.array([r[:3] for r in before + after], float)
    x_lo, x_hi = pts[:, 0].min() - 0.2, pts[:, 0].max() + 0.2
    span = max(0.02, float(np.abs(pts[:, 1:]).max()) * 1.15)
    w, h, pad = 900, 200, 40

    def panel(k: int, name: str) -> np.ndarray:
        img = np.full((h, w, 3), 255, np.uint8)

        def at(x, v):
            return int(pad + (x - x_lo) / (x_hi - x_lo) * (w - 2 * pad)), int(h / 2 - v / span * (h / 2 - 20))

        cv2.line(img, at(x_lo, 0), at(x_hi, 0), (160, 160, 160), 1)
        for rows, colour in ((before, (0, 0, 210)), (after, (0, 150, 0))):
            for r in rows:
                cv2.circle(img, at(r[0], r[k]), 4, colour, -1 if (len(r) < 4 or r[3]) else 1)
        cv2.putText(
            img, f"{name}: +/-{100 * span:.1f} cm", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1
        )
        return img

    title = np.full((24, w, 3), 255, np.uint8)
    cv2.putText(title, f"stem offsets between the passes along the row ({x_lo:.1f} to {x_hi:.1f} m): red before "
                f"the cross-pass tie (half RMS {check.get('half_offset_before_m')} m), green after "
                f"({check.get('half_offset_after_m')} m)", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
    img = np.vstack([title, panel(2, "across"), np.full((4, w, 3), 128, np.uint8), panel(1, "along")])
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write the picture")
    return True


PLANT_HEADER = ["plant", "stem_x_m", "stem_y_m", "points", "height_m", "canopy_width_m", "volume_m3",
                "fruit_count", "trustworthy", "reasons"]  # fmt: skip
FRUIT_HEADER = ["fruit", "plant", "x_m", "y_m", "z_m", "radius_mm", "volume_cm3", "points", "rms_mm", "coverage",
                "L", "a", "b", "trustworthy", "reasons", "truth_id", "found_by",
                "map_radius_mm", "depth_views", "depth_rays", "depth_coverage", "depth_passes", "outline_radius_mm"]  # fmt: skip


def write_products(out: Path, result: Any) -> dict[str, str]:
    """All products of a mapping result into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "trajectory_tum": out / "trajectory.tum",
        "map_ply": out / "map.ply",
        "plants_csv": out / "plants.csv",
        "fruit_csv": out / "fruit.csv",
        "picture": out / "row.png",
        "summary": out / "summary.json",
    }
    write_tum(files["trajectory_tum"], result.times, result.poses)
    write_ply(files["map_ply"], result.points, result.colours)
    write_csv(files["plants_csv"], [p.row() for p in result.plants], PLANT_HEADER)
    write_csv(files["fruit_csv"], [f.row(i) for i, f in enumerate(result.fruits)], FRUIT_HEADER)
    row_picture(files["picture"], result.row_points, result.row_colours, result.plants, result.fruits)
    paths = {k: str(v) for k, v in files.items()}
    tie = next((c for c in result.summary["quality"]["checks"] if c["check"] == "cross_pass"), {})
    if passes_picture(out / "passes.png", tie):
        paths["passes_picture"] = str(out / "passes.png")
    if result.octree is not None:
        from host.mapping.fusion import write_octomap

        paths["octomap_bt"] = str(out / "map.bt")
        result.summary["octomap"]["bt_bytes"] = write_octomap(result.octree, out / "map.bt")
    result.summary["files"] = paths
    files["summary"].write_text(json.dumps(result.summary, indent=2, default=_json_default) + "\n")
    return paths


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON: {type(o).__name__}")
