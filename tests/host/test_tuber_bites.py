"""host.tuber_bites: a view's mask grown back where its colours bit into the outline and the other
views' hull refutes the bite, on a sphere resting on the table seen by a ring of cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import look_at
from host.mesh import marching_cubes
from host.sfm import turntable_cam_from_table
from host.tuber_bites import fill_bites, mend_bitten_masks
from host.turntable_checks import mesh_silhouette
from host.turntable_masks import project

MATRIX = np.array([[1000.0, 0.0, 319.5], [0.0, 1000.0, 239.5], [0.0, 0.0, 1.0]])
SHAPE = (480, 640)
RADIUS = 0.03
CENTRE = np.array([0.0, 0.0, RADIUS])  # resting on the table (z = 0)


def _mesh(spacing: float = 0.001):
    axis = np.arange(-0.04, 0.0401, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = RADIUS - np.sqrt(x**2 + y**2 + z**2)
    vertices, faces = marching_cubes(field.astype(np.float32), np.full(3, -0.04), spacing)
    return vertices + CENTRE, faces


def _poses(views: int = 12) -> dict:
    zero = look_at([0.0, -0.30, 0.12], CENTRE)
    return {f"v{k:02d}": turntable_cam_from_table(zero, 360.0 * k / views) for k in range(views)}


def _surface_points(n: int = 2000) -> np.ndarray:
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(n, 3))
    return CENTRE + RADIUS * directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _scene_masks(masks: dict) -> dict:
    # what differs from the light box: the object and the table round it (the image's lower part)
    table = np.zeros(SHAPE, bool)
    table[200:] = True
    return {name: table | mask for name, mask in masks.items()}


def sphere_views() -> tuple[dict, dict]:
    """(poses, true masks) of the test sphere on its ring of views."""
    vertices, faces = _mesh()
    poses = _poses()
    masks = {n: mesh_silhouette(vertices, faces, p, MATRIX, SHAPE) for n, p in poses.items()}
    return poses, masks


@pytest.fixture(scope="module")
def sphere():
    return sphere_views()


def _bitten(mask: np.ndarray, radius_px: int = 12) -> np.ndarray:
    """The mask with a disc cut out of its lowest outline point (a soil patch taken for table)."""
    ys, xs = np.nonzero(mask)
    low = int(np.argmax(ys))
    bite = np.zeros(SHAPE, np.uint8)
    cv2.circle(bite, (int(xs[low]) + 15, int(ys[low]) - 4), radius_px, 1, -1)
    return mask & (bite == 0)


def test_masks_that_agree_are_left_as_they_are(sphere):
    poses, masks = sphere
    mended, report = fill_bites(masks, poses, MATRIX, _surface_points(), _scene_masks(masks))
    assert report.added_px < 0.02 * sum(_outline(m) for m in masks.values())
    assert report.summary()["median_px"] < 0.05


def test_a_bite_in_two_neighbouring_views_is_filled_back(sphere):
    poses, masks = sphere
    bitten = dict(masks)
    for name in ("v03", "v04"):
        bitten[name] = _bitten(masks[name])
    lost = sum(int((masks[n] & ~bitten[n]).sum()) for n in ("v03", "v04"))
    assert lost > 400
    mended, report = fill_bites(bitten, poses, MATRIX, _surface_points(), _scene_masks(masks))
    for name in ("v03", "v04"):
        still_missing = int((masks[name] & ~mended[name]).sum())
        wrongly_added = int((mended[name] & ~masks[name]).sum())
        assert still_missing < 0.1 * (masks[name] & ~bitten[name]).sum()
        assert wrongly_added < 0.05 * (masks[name] & ~bitten[name]).sum()
    assert report.per_view_px["v03"] > 0.3
    assert bitten["v03"].sum() < masks["v03"].sum()  # the inputs are left untouched


def test_the_passes_fill_in_place_and_report_each_pass(sphere):
    poses, masks = sphere
    bitten = dict(masks)
    bitten["v05"] = _bitten(masks["v05"])
    images = {n: np.full((*SHAPE, 3), 200, np.uint8) for n in masks}
    summary = mend_bitten_masks(
        images, bitten, _scene_masks(masks), poses, MATRIX, _surface_points(), voxel_m=0.002
    )
    assert summary["added_px_per_pass"][0] > 250 and summary["snapped_px"] >= 0
    assert (masks["v05"] & ~bitten["v05"]).sum() < 40


def test_bad_inputs_are_refused_with_one_line(sphere):
    poses, masks = sphere
    points = _surface_points()
    points[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        fill_bites(masks, poses, MATRIX, points, _scene_masks(masks))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fill_bites(masks, poses, MATRIX, np.zeros((5, 2)), _scene_masks(masks))
    with pytest.raises(ValueError, match="camera matrix"):
        fill_bites(masks, poses, np.full((3, 3), np.inf), _surface_points(), _scene_masks(masks))
    with pytest.raises(ValueError, match="voxel_m"):
        fill_bites(masks, poses, MATRIX, _surface_points(), _scene_masks(masks), voxel_m=float("nan"))


def test_few_views_or_points_leave_the_masks_alone(sphere):
    poses, masks = sphere
    few = {n: masks[n] for n in list(masks)[:4]}
    mended, report = fill_bites(few, poses, MATRIX, _surface_points(), _scene_masks(masks))
    assert report.added_px == 0 and all((mended[n] == few[n]).all() for n in few)
    mended, report = fill_bites(masks, poses, MATRIX, _surface_points()[:5], _scene_masks(masks))
    assert report.added_px == 0


def _outline(mask: np.ndarray) -> int:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return sum(len(c) for c in contours)


def test_the_sphere_projects_inside_the_images(sphere):
    poses, masks = sphere
    uv, z = project(_surface_points(), poses["v00"], MATRIX)
    assert (z > 0).all() and (uv[:, 1] < SHAPE[0]).all()
