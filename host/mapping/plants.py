"""The row in the map, pass-through to it, and per-plant segmentation along it -> height, width, volume.

Everything here works in the *row frame*: z up from the floor, x along the row, y across it with y = 0 on
the row's centre line. The row direction is the principal direction of the vehicle's path (it drives
along the row); the centre line is the densest band of plant-height points across that direction, away
from the path itself. Stems are found by geometry: the low band (4-16 cm above the floor, under the
leaves) holds little but stems, so peaks of its point density along x are the plants. Points belong to
the plant whose stem is nearest along the row.

Traits: height = the top of the plant above the floor (the highest level whose points still span more
than a string's width, so the support string above the plant does not count); canopy width = the extent
across the row; volume = the convex hull of the plant's points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.mapping.fusion import statistical_filter


def row_frame(cam_positions: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Gravity frame -> row frame (4x4) from the path (N, 3) and the cloud (M, 3), both z-up."""
    xy = cam_positions[:, :2]
    centre = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - centre, full_matrices=False)
    u = vt[0] / np.linalg.norm(vt[0])
    v = np.array([-u[1], u[0]])
    across = (points[:, :2] - centre) @ v
    path_across = (xy - centre) @ v
    band = (points[:, 2] > 0.1) & (points[:, 2] < 1.4)
    near_path = np.min(np.abs(across[:, None] - np.percentile(path_across, [5, 95])[None]), axis=1) < 0.3
    pick = across[band & ~near_path]
    if pick.size < 50:
        raise ValueError("no plants beside the path: cannot find the row")
    hist, edges = np.histogram(pick, bins=np.arange(pick.min(), pick.max() + 0.02, 0.02))
    offset = float((edges[np.argmax(hist)] + edges[np.argmax(hist) + 1]) / 2)
    t = np.eye(4)
    t[0, :2], t[1, :2] = u, v
    t[0, 3] = -centre @ u
    t[1, 3] = -centre @ v - offset
    along_path = (xy - centre) @ u
    return t, {
        "row_direction": u.round(4).tolist(),
        "path_along_m": [round(float(along_path.min()), 3), round(float(along_path.max()), 3)],
        "row_offset_m": round(offset, 3),
    }


def pass_through(pts: np.ndarray, half_width_m: float, x_range: tuple[float, float], z_min: float = 0.015):
    """Mask of points in the row band: |y| < half width, above the floor, within the driven x range."""
    return (
        (np.abs(pts[:, 1]) < half_width_m)
        & (pts[:, 2] > z_min)
        & (pts[:, 2] < 2.8)
        & (pts[:, 0] > x_range[0])
        & (pts[:, 0] < x_range[1])
    )


def find_stems(pts: np.ndarray, min_gap_m: float = 0.25, band=(0.04, 0.16)) -> list[np.ndarray]:
    """(x, y) of each stem: peaks of the low band's point density along the row."""
    low = pts[(pts[:, 2] > band[0]) & (pts[:, 2] < band[1]) & (np.abs(pts[:, 1]) < 0.12)]
    if len(low) < 20:
        return []
    edges = np.arange(low[:, 0].min() - 0.05, low[:, 0].max() + 0.06, 0.01)
    hist, _ = np.histogram(low[:, 0], bins=edges)
    kernel = np.exp(-0.5 * (np.arange(-5, 6) / 1.5) ** 2)
    smooth = np.convolve(hist, kernel / kernel.sum(), mode="same")
    floor = max(3.0, 0.15 * float(np.percentile(smooth[smooth > 0], 90)))
    order = np.argsort(smooth)[::-1]
    peaks: list[float] = []
    for i in order:
        if smooth[i] < floor:
            break
        x = (edges[i] + edges[i + 1]) / 2
        if all(abs(x - p) >= min_gap_m for p in peaks):
            peaks.append(float(x))
    stems = []
    for x in sorted(peaks):
        near = low[np.abs(low[:, 0] - x) < 0.03]
        stems.append(np.median(near[:, :2], axis=0))
    return stems


@dataclass
class PlantResult:
    id: int
    stem_xy: np.ndarray
    points: int
    height_m: float | None = None
    canopy_width_m: float | None = None
    volume_m3: float | None = None
    fruit_ids: list[int] = field(default_factory=list)
    quality: dict[str, Any] = field(default_factory=dict)
    trustworthy: bool = True
    reasons: list[str] = field(default_factory=list)
    truth: dict[str, Any] | None = None

    def row(self) -> dict[str, Any]:
        return {
            "plant": self.id,
            "stem_x_m": round(float(self.stem_xy[0]), 4),
            "stem_y_m": round(float(self.stem_xy[1]), 4),
            "points": self.points,
            "height_m": _r(self.height_m),
            "canopy_width_m": _r(self.canopy_width_m),
            "volume_m3": _r(self.volume_m3, 6),
            "fruit_count": len(self.fruit_ids),
            "trustworthy": self.trustworthy,
            "reasons": "; ".join(self.reasons),
        }


def _r(v, nd=4):
    return None if v is None else round(float(v), nd)


def plant_top(p: np.ndarray, min_span_m: float = 0.015, slab_m: float = 0.02) -> float:
    """Highest z whose slab [z - slab, z] spans more than ``min_span_m`` horizontally.

    The span is what tells the plant from its string (1.6 mm thick: at most one 5 mm voxel and its noise in
    the map). At 25 mm it also cut a growing tip the map shows narrow (tuning seed 1, plant 3: 0.594 m for
    0.645 m; its top 2 cm spanned 14 x 28 mm); at 15 mm that plant is 0.645 m and no other moves. Every
    point from the top down is a candidate (a window of the sorted heights), not every 1/400th."""
    order = np.argsort(p[:, 2])
    zs, xy = p[order, 2], p[order, :2]
    for i in range(len(zs) - 1, -1, -1):
        lo = int(np.searchsorted(zs, zs[i] - slab_m, side="right"))
        if i + 1 - lo >= 5 and np.max(np.ptp(xy[lo : i + 1], axis=0)) > min_span_m:
            return float(zs[i])
    return float(zs[-1])


def measure_plants(
    pts: np.ndarray, stems: list[np.ndarray], x_range: tuple[float, float], reach_m: float = 0.4
) -> list[PlantResult]:
    """Split the row's points among the stems (nearest along x, within ``reach_m`` of the stem: no leaf of
    a young tomato reaches further) and measure each plant."""
    from scipy.spatial import ConvexHull, QhullError

    if not stems:
        return []
    xs = np.array([s[0] for s in stems])
    owner = np.argmin(np.abs(pts[:, 0][:, None] - xs[None]), axis=1)
    out = []
    for k, s in enumerate(stems):
        p = pts[(owner == k) & (np.linalg.norm(pts[:, :2] - s, axis=1) < reach_m)]
        res = PlantResult(k, s, len(p))
        if len(p) < 200:
            res.trustworthy, res.reasons = False, [f"only {len(p)} points"]
            out.append(res)
            continue
        p = p[statistical_filter(p, 16, 2.5)]
        top = plant_top(p)
        body = p[p[:, 2] <= top]
        res.height_m = top
        res.canopy_width_m = float(np.ptp(body[:, 1]))
        try:
            res.volume_m3 = float(ConvexHull(body).volume)
        except QhullError:
            res.reasons.append("convex hull failed")
        edge = min(x_range[1] - s[0], s[0] - x_range[0])
        res.quality = {"points": len(body), "distance_to_path_end_m": round(float(edge), 3)}
        if edge < 0.3:
            res.trustworthy = False
            res.reasons.append("at the end of the driven path: partly seen")
        if res.volume_m3 is None:
            res.trustworthy = False
        out.append(res)
    _flag_gaps(out)
    _flag_row_ends(out, pts)
    return out


def _flag_gaps(
    plants: list[PlantResult], factor: float = 1.6, min_gap_m: float = 0.6, narrow: float = 0.7
) -> None:
    """A gap between found stems much wider than the row's pitch (its lower quartile of gaps) is a stem
    missed: the plants either side of it may hold that plant's points, so their traits are not trusted.
    A gap much narrower than the pitch (under ``narrow`` x it: plants are set out at a pitch, the
    simulator's at 0.42-0.58 m) holds a false stem (a low leaf or fruit in the stem band): it took points
    from the plants either side, so those and the pair are not trusted. (Tuning seed 1: the plant beside
    a stem found 0.24 m from the next at a 0.48 m pitch was 40 % short in volume, trusted.)"""
    if len(plants) < 3:
        return
    xs = np.array([p.stem_xy[0] for p in plants])
    gaps = np.diff(xs)
    pitch = float(np.percentile(gaps, 25))
    limit = max(min_gap_m, factor * pitch)
    for i in np.flatnonzero(gaps > limit):
        for p in (plants[i], plants[i + 1]):
            p.trustworthy = False
            p.reasons.append(f"a stem was probably missed beside it ({gaps[i]:.2f} m to the next, pitch "
                             f"{pitch:.2f} m): it may hold that plant's points")  # fmt: skip
    for i in np.flatnonzero(gaps < narrow * pitch):
        for p in plants[max(i - 1, 0) : i + 3]:
            p.trustworthy = False
            p.reasons.append(f"stems {gaps[i]:.2f} m apart at x {xs[i]:.2f} m (pitch {pitch:.2f} m): one is "
                             "probably false and took points from the plants beside it")  # fmt: skip


def _flag_row_ends(plants: list[PlantResult], pts: np.ndarray, reach_m: float = 0.4) -> None:
    """The row's canopy (points above 20 cm) going on further past the first or last stem than a leaf
    reaches is a plant whose stem was not found: its points are in the end plant. (Report seed 11: the
    canopy went on 0.65 m past the last stem, which came out 40 % over in volume, trusted; every other
    row end of seeds 1, 11, 12, 21 went on 0.14-0.32 m.)"""
    canopy = pts[pts[:, 2] > 0.2, 0]
    if not plants or len(canopy) < 100:
        return
    lo, hi = np.percentile(canopy, [0.1, 99.9])
    for plant, beyond in ((plants[0], plants[0].stem_xy[0] - lo), (plants[-1], hi - plants[-1].stem_xy[0])):
        if beyond > reach_m:
            plant.trustworthy = False
            plant.reasons.append(f"the row's canopy goes on {beyond:.2f} m past it (a leaf reaches {reach_m} m): "
                                 "a plant beyond it was probably missed and its points are in this one")  # fmt: skip


def assign_fruit(plants: list[PlantResult], fruit_centres: np.ndarray) -> list[int | None]:
    """Plant id of each fruit (nearest stem along the row)."""
    if not plants or not len(fruit_centres):
        return [None] * len(fruit_centres)
    xs = np.array([p.stem_xy[0] for p in plants])
    idx = np.argmin(np.abs(fruit_centres[:, 0][:, None] - xs[None]), axis=1)
    for f, k in enumerate(idx):
        plants[int(k)].fruit_ids.append(f)
    return [int(plants[int(k)].id) for k in idx]
