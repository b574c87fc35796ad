"""The evidence that tells candidate rotations apart, beyond "the partial view fits the twin's shape".

On a near-ellipsoidal tuber several rotations about the pin fit the shape alike (a one-way fit only asks
that the view lie on the twin somewhere), so each candidate is also judged by:

- **skin colour** (:func:`skin_signal`, :func:`colour_agreement`): the skin's grey level band-passed at
  two scales, ~3 mm (lenticels, the net) and ~8 mm (blotches, soil patches), each normalised per cloud:
  the lit belt view and the twin's albedo differ by shading and exposure, which these drop, while the
  pattern itself is the tuber's own. Agreement is the correlation of the two clouds' signals at
  corresponding points, per scale and averaged;
- **the belt contact** (:func:`belt_evidence`, only when the partial cloud is in the conveyor's belt
  frame: z up, belt at z = 0): the tuber rests on the belt and is seen from above, so under the right
  rotation the twin, brought into the belt frame, stands on z = 0 (nothing below the belt), its upper
  surface is the one the camera saw (same height per plan cell), and it covers no belt the camera saw
  bare (its plan view stays inside the seen footprint, allowing for the edge-on equator band the camera
  misses). A wrong rotation that still fits the view one way puts part of the twin through the belt or
  over seen belt;
- **the combined colour-geometry residual** (:func:`combined_residual`), weighted as the published
  method weights its coloured ICP: 90 % colour, 10 % geometry, each in units of its own noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

GREY = np.array([0.299, 0.587, 0.114])
SCALES_M = (0.003, 0.008)  # band-pass radii: lenticels / net, then blotches and soil patches
CELL_M = 0.002  # plan-view grid of the belt evidence
SEEN_MIN_HEIGHT_M = 0.008  # the conveyor segments what stands 6 mm above the belt: higher twin cells are seen
FOOTPRINT_SLACK_CELLS = 2  # the equator band is seen edge-on and missed: 4 mm of slack round the footprint


def skin_signal(points: np.ndarray, colors01: np.ndarray) -> np.ndarray:
    """(N, len(SCALES_M)) band-passed, normalised grey of a cloud (colours in 0..1): per scale, the grey
    minus its mean within that radius, minus the finer scale's part, each column zero mean, unit std.
    The mean over a ball is taken over a regular subsample of the cloud holding ~25 points per ball, so
    the cost does not grow with the radius."""
    grey = np.asarray(colors01, float) @ GREY
    spacing = 0.001  # the clouds are voxelised at 1 mm
    out, previous = [], grey
    for radius in SCALES_M:
        per_ball = np.pi * (radius / spacing) ** 2
        stride = max(1, int(per_ball // 25))
        sub = np.arange(0, len(points), stride)
        k = int(min(len(sub), max(8, round(per_ball / stride))))
        _, idx = cKDTree(points[sub]).query(points, k=k, workers=-1)
        smooth = grey[sub][idx].mean(axis=1)
        band = previous - smooth
        out.append((band - band.mean()) / (band.std() + 1e-9))
        previous = smooth
    return np.stack(out, axis=1)


def colour_agreement(src_sig: np.ndarray, dst_sig: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean over the scales of the correlation of the two signals at corresponding points (-1 if too
    few pairs)."""
    i, j = pairs
    if len(i) < 50:
        return -1.0
    a, b = src_sig[i], dst_sig[j]
    corr = [float(np.corrcoef(a[:, s], b[:, s])[0, 1]) for s in range(a.shape[1])]
    return float(np.nanmean(corr)) if np.isfinite(corr).any() else -1.0


def correspondences(
    src_points: np.ndarray, dst_tree: cKDTree, t: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source index, target index, distance) of the source points with a target within ``distance``."""
    moved = src_points @ t[:3, :3].T + t[:3, 3]
    d, idx = dst_tree.query(moved, distance_upper_bound=distance, workers=-1)
    ok = np.isfinite(d)
    return np.flatnonzero(ok), idx[ok], d[ok]


def combined_residual(
    geo_rmse: float, colour_corr: float, noise_m: float, colour_weight: float = 0.9
) -> float:
    """The published weighting: ``colour_weight`` colour, the rest geometry. Geometry is the RMSE in
    units of the clouds' own surface noise; colour is the mean squared difference of the normalised skin
    signals, 2 (1 - correlation), which is 0 for the same pattern and 2 for unrelated ones."""
    geometry = (geo_rmse / max(noise_m, 1e-5)) ** 2
    colour = 2.0 * (1.0 - colour_corr)
    return float(colour_weight * colour + (1.0 - colour_weight) * geometry)


@dataclass(frozen=True)
class BeltEvidence:
    below_mm: float  # how far the twin reaches through the belt (0.5th percentile of its height)
    top_mm: float  # median |difference| of the twin's and the view's upper surfaces per inner plan cell
    above_seen: float  # share of inner plan cells where the twin stands 3 mm above the seen surface
    over_bare_belt: float  # share of the twin's seen plan cells lying on belt the camera saw bare

    def as_dict(self) -> dict[str, float]:
        return {
            "below_belt_mm": round(self.below_mm, 3),
            "top_mm": round(self.top_mm, 3),
            "above_seen": round(self.above_seen, 4),
            "over_bare_belt": round(self.over_bare_belt, 4),
        }


def _top_grid(points: np.ndarray, lo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Highest z per plan cell (-inf where empty)."""
    ij = np.floor((points[:, :2] - lo) / CELL_M).astype(np.int64)
    ok = (ij >= 0).all(axis=1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    top = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(top, ij[ok, 0] * shape[1] + ij[ok, 1], points[ok, 2])
    return top.reshape(shape)


def belt_evidence(src_points: np.ndarray, dst_points: np.ndarray, t: np.ndarray) -> BeltEvidence:
    """How well the twin, brought into the belt frame by the inverse of ``t``, rests on the belt under
    the view (see the module docstring). Upper surfaces are compared on inner cells only (two cells in
    from the seen outline): on the steep rim a cell's highest sample depends on where the samples fell."""
    from scipy.ndimage import binary_dilation, binary_erosion

    twin = (dst_points - t[:3, 3]) @ t[:3, :3]  # R^T (q - t): twin -> belt frame
    lo = np.minimum(src_points[:, :2].min(axis=0), twin[:, :2].min(axis=0)) - 2 * CELL_M
    hi = np.maximum(src_points[:, :2].max(axis=0), twin[:, :2].max(axis=0)) + 2 * CELL_M
    shape = tuple(np.ceil((hi - lo) / CELL_M).astype(int) + 1)
    if shape[0] * shape[1] > 4_000_000:  # a twin far off the view: nothing rests anywhere
        return BeltEvidence(np.inf, np.inf, 1.0, 1.0)
    seen, model = _top_grid(src_points, lo, shape), _top_grid(twin, lo, shape)
    footprint = np.isfinite(seen)
    inner = binary_erosion(footprint, iterations=2) & np.isfinite(model)
    diff = model[inner] - seen[inner]
    top = float(np.median(np.abs(diff))) if len(diff) else np.inf
    above = float(np.mean(diff > 0.003)) if len(diff) else 1.0
    visible = model > SEEN_MIN_HEIGHT_M
    slack = binary_dilation(footprint, iterations=FOOTPRINT_SLACK_CELLS)
    over = float((visible & ~slack).sum() / max(int(visible.sum()), 1))
    below = max(0.0, -float(np.percentile(twin[:, 2], 0.5)))
    return BeltEvidence(below * 1000, top * 1000, above, over)
