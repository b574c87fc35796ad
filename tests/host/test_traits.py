"""host.traits and the mesh tools of host.dense on shapes with closed-form answers."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import trimesh

from agent.errors import ReconstructionError
from host.dense import marching_tetrahedra, mesh_area, mesh_volume
from host.traits import level_by_plane, plant_traits, plot_three_sides, tuber_traits, write_traits


def _ellipsoid_mesh(a: float, b: float, c: float, spacing: float = 0.001):
    half = 1.2 * max(a, b, c)
    axis = np.arange(-half, half + spacing, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    # a distance-like field: positive inside, zero on the ellipsoid
    field = min(a, b, c) * (1.0 - np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2))
    return marching_tetrahedra(field, np.array([axis[0]] * 3), spacing)


def test_marching_tetrahedra_gives_a_watertight_outward_mesh():
    vertices, faces = _ellipsoid_mesh(0.03, 0.03, 0.03, 0.002)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh_volume(vertices, faces) == pytest.approx(4 / 3 * math.pi * 0.03**3, rel=0.01)
    assert mesh_area(vertices, faces) == pytest.approx(4 * math.pi * 0.03**2, rel=0.02)


def test_tuber_traits_of_an_ellipsoid():
    a, b, c = 0.045, 0.03, 0.025
    vertices, faces = _ellipsoid_mesh(a, b, c)
    traits = tuber_traits(vertices, faces)
    volume = 4 / 3 * math.pi * a * b * c
    assert traits["volume_m3"] == pytest.approx(volume, rel=0.005)
    assert traits["axis_lengths_m"] == pytest.approx([2 * a, 2 * b, 2 * c], abs=5e-4)
    assert traits["convexity"] == pytest.approx(1.0, abs=0.01)
    assert traits["aspect_ratio"] == pytest.approx(a / c, rel=0.02)
    # sphericity of this ellipsoid (Knud Thomsen's surface approximation, about 1 % accurate)
    p = 1.6075
    area = 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    assert traits["sphericity"] == pytest.approx(np.cbrt(36 * math.pi * volume**2) / area, rel=0.02)
    assert traits["volume_to_surface_m"] == pytest.approx(traits["volume_m3"] / traits["surface_area_m2"])


def test_inside_out_mesh_is_refused():
    vertices, faces = _ellipsoid_mesh(0.02, 0.02, 0.02, 0.002)
    with pytest.raises(ReconstructionError, match="traits/tuber"):
        tuber_traits(vertices, faces[:, ::-1])


def test_plant_traits_from_a_known_point_set():
    rng = np.random.default_rng(0)
    stem = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(0.1, 0.3, 50)])
    leaf = np.column_stack([rng.uniform(-0.08, 0.08, 400), rng.uniform(-0.02, 0.02, 400), np.full(400, 0.2)])
    traits = plant_traits(np.vstack([stem, leaf]), base_z=0.1)
    assert traits["height_m"] == pytest.approx(0.2)
    assert traits["width_x_m"] == pytest.approx(0.16, abs=0.002)
    assert traits["width_m"] >= traits["width_x_m"]
    assert traits["box_volume_m3"] == pytest.approx(traits["height_m"] * traits["width_m"] ** 2)
    assert 0 < traits["convex_hull_volume_m3"] < traits["box_volume_m3"]
    inflated = plant_traits(np.vstack([stem, leaf]), base_z=0.1, inflation=0.002)
    assert inflated["height_m"] == pytest.approx(0.198)


def test_levelling_puts_a_tilted_table_on_z0():
    rng = np.random.default_rng(2)
    table = np.column_stack([rng.uniform(-0.1, 0.1, (500, 2)), np.zeros(500)])
    rotation = trimesh.transformations.rotation_matrix(0.2, [1, 0.5, 0])[:3, :3]
    tilted = table @ rotation.T + [0.01, 0.02, 0.3]
    levelled, _, inliers = level_by_plane(tilted, threshold=0.001)
    assert inliers.all()
    assert np.abs(levelled[:, 2]).max() < 1e-6


def test_traits_files_and_picture(tmp_path):
    traits = {"kind": "tuber", "volume_m3": 1.5e-4, "axis_lengths_m": [0.09, 0.06, 0.05], "quality": []}
    csv_path, json_path = write_traits(traits, tmp_path)
    assert json.loads(json_path.read_text())["axis_lengths_m"] == [0.09, 0.06, 0.05]
    rows = list(csv.DictReader(csv_path.open()))
    assert float(rows[0]["axis_lengths_m_2"]) == 0.05 and float(rows[0]["volume_m3"]) == 1.5e-4
    points = np.random.default_rng(0).normal(size=(500, 3))
    picture = plot_three_sides(points, None, tmp_path / "cloud.png", title="test")
    assert picture.stat().st_size > 1000


def _sphere_views(radius: float, centre: np.ndarray, count: int = 12, elevation_deg: float = 20.0):
    """Exact silhouettes of a sphere from a ring of cameras (160x120, f = 200 px) looking at it."""
    from host.sfm import turntable_cam_from_table

    k = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    distance = 0.3
    e = math.radians(elevation_deg)
    eye = centre + np.array([0.0, -distance * math.cos(e), distance * math.sin(e)])
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    zero = np.eye(4)
    zero[:3, :3] = np.stack([right, down, forward])
    zero[:3, 3] = -zero[:3, :3] @ eye
    v, u = np.mgrid[0:120, 0:160]
    rays = np.stack([(u - 79.5) / 200.0, (v - 59.5) / 200.0, np.ones_like(u, dtype=float)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    masks, poses = {}, {}
    for i in range(count):
        pose = turntable_cam_from_table(zero, i * 360.0 / count)
        c = pose[:3, :3] @ centre + pose[:3, 3]  # sphere centre in the camera frame
        along = rays @ c
        miss = np.linalg.norm(rays * along[..., None] - c, axis=-1)
        masks[str(i)], poses[str(i)] = miss < radius, pose
    return masks, poses, k


def test_visual_hull_of_a_sphere_contains_it_and_is_tight_sideways():
    from host.dense import visual_hull

    centre = np.array([0.0, 0.0, 0.03])
    masks, poses, k = _sphere_views(0.03, centre)
    hull = visual_hull(masks, poses, k, (centre - 0.05, centre + 0.05), 0.001)
    volume = 4 / 3 * math.pi * 0.03**3
    assert volume * 0.98 < hull.volume < volume * 1.25  # caps no camera grazes stay loose
    extent = np.ptp(hull.vertices, axis=0)
    assert extent[:2] == pytest.approx([0.06, 0.06], abs=0.002)
    assert trimesh.Trimesh(hull.vertices, hull.faces, process=False).is_watertight


def test_tolerated_misses_survive_one_bad_silhouette():
    from host.dense import visual_hull

    centre = np.array([0.0, 0.0, 0.03])
    masks, poses, k = _sphere_views(0.03, centre)
    masks["3"] = np.zeros_like(masks["3"])  # a view where the object vanished (edge-on leaf, bad mask)
    with pytest.raises(ReconstructionError, match="dense/hull"):
        visual_hull(masks, poses, k, (centre - 0.05, centre + 0.05), 0.002)
    hull = visual_hull(masks, poses, k, (centre - 0.05, centre + 0.05), 0.002, tolerated_misses=1)
    assert hull.volume > 4 / 3 * math.pi * 0.03**3 * 0.98
