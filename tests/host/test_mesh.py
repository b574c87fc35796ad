"""host.mesh.marching_cubes (scikit-image) in place of host.dense.marching_tetrahedra: the same
watertight, outward mesh and the same volume accuracy, on shapes with closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from host.dense import marching_tetrahedra, mesh_area, mesh_volume
from host.mesh import marching_cubes


def _ellipsoid_field(a: float, b: float, c: float, spacing: float):
    half = 1.2 * max(a, b, c)
    axis = np.arange(-half, half + spacing, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = min(a, b, c) * (1.0 - np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2))
    return field.astype(np.float32), np.array([axis[0]] * 3)


@pytest.mark.parametrize("shape", [(0.03, 0.03, 0.03), (0.045, 0.03, 0.025)])
def test_watertight_outward_and_as_accurate_as_the_tetrahedra(shape):
    field, origin = _ellipsoid_field(*shape, 0.002)
    vertices, faces = marching_cubes(field, origin, 0.002)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    truth = 4 / 3 * math.pi * np.prod(shape)
    volume = mesh_volume(vertices, faces)
    assert volume == pytest.approx(truth, rel=0.01)  # positive: the faces point outwards
    tet_vertices, tet_faces = marching_tetrahedra(field, origin, 0.002)
    tet_error = abs(mesh_volume(tet_vertices, tet_faces) / truth - 1)
    assert abs(volume / truth - 1) <= tet_error + 0.002
    assert len(faces) < 0.5 * len(tet_faces)  # fewer triangles for the same surface
    if shape[0] == shape[1] == shape[2]:
        assert mesh_area(vertices, faces) == pytest.approx(4 * math.pi * shape[0] ** 2, rel=0.02)


def test_the_level_and_the_origin_are_honoured():
    field, origin = _ellipsoid_field(0.02, 0.02, 0.02, 0.002)
    shifted = origin + np.array([1.0, -2.0, 0.5])
    vertices, faces = marching_cubes(field, shifted, 0.002, level=0.005)
    centre = vertices.mean(axis=0)
    np.testing.assert_allclose(centre, [1.0, -2.0, 0.5], atol=1e-3)
    # field = 0.02 - r on a sphere: level 0.005 is the sphere of radius 0.015
    assert mesh_volume(vertices, faces) == pytest.approx(4 / 3 * math.pi * 0.015**3, rel=0.02)


def test_no_crossing_gives_an_empty_mesh_and_bad_grids_are_refused():
    for field in (np.ones((4, 4, 4)), -np.ones((4, 4, 4)), np.full((4, 4, 4), np.nan)):
        vertices, faces = marching_cubes(field, np.zeros(3), 0.01)
        assert vertices.shape == (0, 3) and faces.shape == (0, 3)
    with pytest.raises(ValueError, match="3-D grid"):
        marching_cubes(np.ones((4, 4)), np.zeros(3), 0.01)
