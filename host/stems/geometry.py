"""Local shape of a stem cloud: PCA per neighbourhood, Otsu's split, the axis from normals."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError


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
