"""Iso-surfaces of fields on regular grids: ``marching_cubes`` (scikit-image's, Lewiner et al. 2003).

The same call as the hand-written ``host.dense.marching_tetrahedra`` it replaces: ``field`` sampled
at ``origin + spacing * (i, j, k)``, the surface ``{field == level}`` as (vertices, faces), faces
oriented so their normals point towards lower field values (outwards when the field is positive
inside), vertices on shared cell edges merged, so a closed level set gives a watertight mesh.

scikit-image's C implementation is about 20x faster on a hull grid for the same volume accuracy,
with about a third of the faces (one cube is up to 4 triangles, not up to 12 through 6 tetrahedra);
figures: ``python bench/library_bench.py``.
"""

from __future__ import annotations

import numpy as np
from skimage.measure import marching_cubes as _skimage_marching_cubes


def marching_cubes(
    field: np.ndarray, origin: np.ndarray, spacing: float, level: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh ``(vertices (V, 3) float64, faces (F, 3) int64)`` of ``{field == level}``;
    empty arrays when the field does not cross the level."""
    field = np.asarray(field, dtype=np.float32)
    if field.ndim != 3 or min(field.shape) < 2:
        raise ValueError(f"marching_cubes needs a 3-D grid of at least 2 nodes a side, got {field.shape}")
    finite = field[np.isfinite(field)]
    if finite.size == 0 or not (finite.min() < level < finite.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    # scikit-image's "descent" winds the faces so their normals point up the field (into a positive
    # inside); "ascent" gives the outward orientation mesh_volume and the traits expect (checked in
    # tests/host/test_mesh.py by the sign of the enclosed volume)
    vertices, faces, _normals, _values = _skimage_marching_cubes(
        field, level=level, spacing=(spacing,) * 3, gradient_direction="ascent", allow_degenerate=False
    )
    return np.asarray(origin, float) + vertices.astype(np.float64), faces.astype(np.int64)
