"""Point-cloud helpers: PLY round trip, outlier removal, voxels, plane RANSAC, rotations, clusters."""

from __future__ import annotations

import numpy as np
import pytest

from agent.errors import StorageError
from host.cloud import (
    euclidean_clusters,
    fit_plane_ransac,
    read_ply,
    rotation_between,
    statistical_outlier_removal,
    voxel_downsample,
    write_ply,
)


def test_ply_round_trip_keeps_points_colours_and_extra(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(500, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    temperature = rng.uniform(15, 35, size=500).astype(np.float32)
    path = write_ply(tmp_path / "c.ply", points, colors, {"temperature": temperature})
    header = path.read_bytes()[:400]
    assert b"format binary_little_endian 1.0" in header
    assert b"property uchar red" in header and b"property float temperature" in header
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.colors, colors)
    np.testing.assert_array_equal(cloud.extra["temperature"], temperature)


def test_ply_float_colours_and_points_only(tmp_path):
    points = np.array([[0, 0, 0], [1, 2, 3]], dtype=np.float64)
    write_ply(tmp_path / "a.ply", points, colors=np.array([[1.0, 0.5, 0.0], [0, 0, 1]]))
    cloud = read_ply(tmp_path / "a.ply")
    assert cloud.colors.tolist() == [[255, 128, 0], [0, 0, 255]]
    write_ply(tmp_path / "b.ply", points)
    cloud = read_ply(tmp_path / "b.ply")
    assert cloud.colors is None and cloud.extra == {}
    np.testing.assert_allclose(cloud.points, points)


def test_read_ascii_ply_with_faces_after_vertices(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 10 20 30\n1 0 0 40 50 60\n0 1 0 70 80 90\n3 0 1 2\n"
    )
    (tmp_path / "t.ply").write_text(text)
    cloud = read_ply(tmp_path / "t.ply")
    assert cloud.points.shape == (3, 3) and cloud.colors[2].tolist() == [70, 80, 90]


def test_read_ply_rejects_garbage(tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"not a ply\n")
    with pytest.raises(StorageError):
        read_ply(tmp_path / "bad.ply")
    points = np.zeros((10, 3), np.float32)
    data = write_ply(tmp_path / "cut.ply", points).read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-7])
    with pytest.raises(StorageError, match="truncated"):
        read_ply(tmp_path / "cut.ply")


def test_statistical_outlier_removal_drops_far_points():
    rng = np.random.default_rng(2)
    cluster = rng.normal(scale=0.01, size=(1000, 3))
    outliers = rng.uniform(0.5, 1.0, size=(20, 3))
    keep = statistical_outlier_removal(np.vstack([cluster, outliers]), k=20, std_ratio=1.0)
    assert not keep[1000:].any()
    assert keep[:1000].mean() > 0.8


def test_voxel_downsample_averages_per_cell():
    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.5, 0.5]])
    colors = np.array([[0, 0, 0], [100, 200, 50], [9, 9, 9]], dtype=np.uint8)
    result = voxel_downsample(points, 0.1, colors, {"t": np.array([10.0, 20.0, 5.0])})
    assert len(result.points) == 2
    order = np.argsort(result.points[:, 0])
    np.testing.assert_allclose(result.points[order[0]], [0.02, 0.02, 0.02])
    assert result.colors[order[0]].tolist() == [50, 100, 25]
    assert result.extra["t"][order].tolist() == [15.0, 5.0]


def test_fit_plane_ransac_finds_tilted_plane_among_clutter():
    rng = np.random.default_rng(3)
    normal_true = np.array([0.1, -0.2, 1.0])
    normal_true /= np.linalg.norm(normal_true)
    u = np.cross(normal_true, [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal_true, u)
    plane = rng.uniform(-1, 1, (2000, 1)) * u + rng.uniform(-1, 1, (2000, 1)) * v + 0.3 * normal_true
    plane += rng.normal(scale=0.002, size=plane.shape)
    clutter = rng.uniform(-1, 1, size=(800, 3))
    normal, d, inliers = fit_plane_ransac(np.vstack([plane, clutter]), threshold=0.01, iterations=300, seed=0)
    if normal @ normal_true < 0:
        normal, d = -normal, -d
    assert np.degrees(np.arccos(min(1.0, normal @ normal_true))) < 0.5
    assert abs(d + 0.3) < 0.003
    assert inliers[:2000].mean() > 0.98 and inliers[2000:].mean() < 0.05


@pytest.mark.parametrize(
    "a,b",
    [
        ([1, 0, 0], [0, 0, 1]),
        ([0.2, 0.3, -0.9], [0.5, 0.5, 0.1]),
        ([0, 0, 1], [0, 0, 1]),
        ([0, 0, 1], [0, 0, -2]),
        ([1, 1, 0], [-1, -1, 0]),
    ],
)
def test_rotation_between_maps_a_onto_b(a, b):
    rotation = rotation_between(a, b)
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(rotation @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(rotation), 1.0)


def test_euclidean_clusters_labels_by_size_and_drops_small():
    rng = np.random.default_rng(4)
    big = rng.normal(scale=0.01, size=(300, 3))
    small = rng.normal(scale=0.01, size=(100, 3)) + [1, 0, 0]
    tiny = rng.normal(scale=0.001, size=(3, 3)) + [0, 1, 0]
    labels = euclidean_clusters(np.vstack([small, tiny, big]), radius=0.05, min_size=10)
    assert set(labels[103:]) == {0} and set(labels[:100]) == {1} and set(labels[100:103]) == {-1}


def test_euclidean_clusters_refuses_a_cloud_far_denser_than_its_radius(monkeypatch):
    # fresh pose-less seed 3148: the pairs' list outgrew the machine and ended the process (bad_alloc)
    import host.cloud as cloud
    from agent.errors import ReconstructionError

    monkeypatch.setattr(cloud, "MAX_CLUSTER_PAIRS", 1_000_000)
    dense = np.random.default_rng(5).uniform(0, 0.01, size=(3000, 3))  # ~4.5 M pairs within 20 mm
    with pytest.raises(ReconstructionError, match="pairs"):
        euclidean_clusters(dense, radius=0.02)
    labels = euclidean_clusters(dense[:1000], radius=0.02)  # ~0.5 M pairs: clustered as before
    assert set(labels) == {0}


@pytest.mark.parametrize("radius", [float("nan"), float("inf"), -1.0])
def test_euclidean_clusters_refuses_a_radius_that_is_not_a_finite_number_at_least_zero(radius):
    with pytest.raises(ValueError, match="radius"):
        euclidean_clusters(np.zeros((4, 3)), radius=radius)
