"""host.turntable_checks.carved_band_px: the band of each view's mask that the other views carved away
(masks that disagree between views), on a sphere's mesh seen by a ring of cameras."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import look_at
from host.mesh import marching_cubes
from host.sfm import turntable_cam_from_table
from host.turntable_checks import carved_band_px, check_carved_silhouettes, mesh_silhouette

MATRIX = np.array([[1000.0, 0.0, 319.5], [0.0, 1000.0, 239.5], [0.0, 0.0, 1.0]])
SHAPE = (480, 640)
RADIUS = 0.03


def _sphere_mesh(spacing: float = 0.001):
    axis = np.arange(-0.04, 0.0401, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = (RADIUS - np.sqrt(x**2 + y**2 + z**2)).astype(np.float32)
    vertices, faces = marching_cubes(field, np.full(3, -0.04), spacing)
    return vertices + [0.0, 0.0, RADIUS], faces


def _poses(views: int = 8) -> dict:
    zero = look_at([0.0, -0.30, 0.12], [0.0, 0.0, RADIUS])
    return {f"v{k}": turntable_cam_from_table(zero, 360.0 * k / views) for k in range(views)}


@pytest.fixture(scope="module")
def sphere():
    vertices, faces = _sphere_mesh()
    poses = _poses()
    masks = {n: mesh_silhouette(vertices, faces, p, MATRIX, SHAPE) for n, p in poses.items()}
    return vertices, faces, poses, masks


def test_the_silhouette_is_the_sphere_projected(sphere):
    vertices, faces, poses, masks = sphere
    # a sphere's outline is an ellipse-like disc: its area against the cone's (r / sqrt(d^2 - r^2))
    centre = -poses["v0"][:3, :3].T @ poses["v0"][:3, 3]
    distance = np.linalg.norm(centre - [0.0, 0.0, RADIUS])
    expected_radius_px = MATRIX[0, 0] * RADIUS / np.sqrt(distance**2 - RADIUS**2)
    area = masks["v0"].sum()
    assert area == pytest.approx(np.pi * expected_radius_px**2, rel=0.03)


def test_masks_that_agree_leave_no_band(sphere):
    vertices, faces, poses, masks = sphere
    bands = carved_band_px(vertices, faces, masks, poses, MATRIX)
    assert len(bands) == len(poses)
    assert max(bands.values()) < 0.05


def test_a_mask_holding_what_the_others_carved_shows_its_band(sphere):
    vertices, faces, poses, masks = sphere
    wider = dict(masks)
    # a patch on one view's outline that the other views cut away (their hull does not hold it)
    grown = cv2.dilate(masks["v3"].astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) > 0
    wider["v3"] = grown
    bands = carved_band_px(vertices, faces, wider, poses, MATRIX)
    assert bands["v3"] == pytest.approx(3.0, abs=0.5)
    assert max(v for n, v in bands.items() if n != "v3") < 0.05


def test_a_view_behind_the_camera_or_an_empty_mask_is_skipped(sphere):
    vertices, faces, poses, masks = sphere
    empty = {"v0": np.zeros(SHAPE, bool), "v1": masks["v1"]}
    assert set(carved_band_px(vertices, faces, empty, poses, MATRIX)) == {"v1"}
    behind = np.eye(4)
    behind[2, 3] = -0.01  # the sphere straddles the camera's plane
    assert not mesh_silhouette(vertices, faces, behind, MATRIX, SHAPE).any()


def test_the_check_flags_masks_that_disagree_and_passes_those_that_agree(sphere):
    vertices, faces, poses, masks = sphere
    hull = SimpleNamespace(vertices=vertices, faces=faces)
    options = SimpleNamespace(max_carved_band_px=0.2)
    quality: list[str] = []
    figures = check_carved_silhouettes(hull, masks, poses, MATRIX, options, quality)
    assert quality == [] and figures["median_px"] < 0.05
    # every mask holds a patch the hull (carved by the others) lacks: the median view shows a band
    wider = {
        n: cv2.dilate(m.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))) > 0
        for n, m in masks.items()
    }
    figures = check_carved_silhouettes(hull, wider, poses, MATRIX, options, quality)
    assert figures["median_px"] > 0.5
    assert len(quality) == 1 and "masks disagree between views" in quality[0]
