"""The simulated rig's renderer and scenes, checked against geometry and their own ground truth."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from agent.drivers.sim import texture as tx
from agent.drivers.sim.render import Planar, Sphere, Temperature, render_primitives, rigid
from agent.drivers.sim.scene import (
    SCENE_NAMES,
    PinholeCamera,
    Scene,
    default_camera_for,
    look_at,
    make_scene,
    right_of,
    rotation_z,
)

SMALL = PinholeCamera.from_fov(320, 240, 300.0)


def backproject(camera: PinholeCamera, world_to_cam: np.ndarray, depth: np.ndarray, mask: np.ndarray):
    """World points of the pixels in ``mask`` from a depth map."""
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(float)
    cam_pts = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    rot, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
    return (cam_pts - t) @ rot  # R^T (x - t)


def project(camera: PinholeCamera, world_to_cam: np.ndarray, points: np.ndarray):
    cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    return camera.project(cam), cam[:, 2]


@pytest.fixture(scope="module")
def tuber_scene():
    return make_scene("tuber", seed=3)


# --- cameras and poses


def test_camera_dict_round_trip_and_intrinsics():
    cam = PinholeCamera.from_fov(1280, 720, 1000.0)
    assert cam.cx == pytest.approx(639.5) and cam.cy == pytest.approx(359.5)
    assert PinholeCamera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam
    np.testing.assert_allclose(cam.K, [[1000, 0, 639.5], [0, 1000, 359.5], [0, 0, 1]])
    with pytest.raises(ValueError):
        PinholeCamera(0, 10, 1.0, 1.0, 0.0, 0.0)


def test_look_at_puts_target_on_axis_and_keeps_up_up():
    cam = PinholeCamera.from_fov(640, 480, 500.0)
    pose = look_at((0.3, -0.4, 0.2), (0.0, 0.0, 0.05))
    (uv,), (z,) = project(cam, pose, np.array([[0.0, 0.0, 0.05]]))
    np.testing.assert_allclose(uv, [cam.cx, cam.cy], atol=1e-9)
    assert z == pytest.approx(math.dist((0.3, -0.4, 0.2), (0, 0, 0.05)))
    (above,), _ = project(cam, pose, np.array([[0.0, 0.0, 0.10]]))
    assert above[1] < cam.cy  # higher in the world = higher in the image (smaller v)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


def test_look_at_straight_down_for_the_gantry():
    cam = PinholeCamera.from_fov(640, 480, 500.0)
    pose = look_at((0.2, 0.1, 1.0), (0.2, 0.1, 0.0), up=(0.0, 0.0, 1.0))  # degenerate up: falls back
    np.testing.assert_allclose(pose[2, :3], [0, 0, -1], atol=1e-12)  # looks along -z
    (east, north), _ = project(cam, pose, np.array([[0.3, 0.1, 0.0], [0.2, 0.2, 0.0]]))
    assert east[0] > cam.cx and east[1] == pytest.approx(cam.cy)  # world +x is image right
    assert north[1] < cam.cy  # world +y is image up


# --- scenes: determinism, API


def test_scenes_are_deterministic_from_name_seed_and_params():
    for name in SCENE_NAMES:
        cam, pose = default_camera_for(name)
        small_pose = pose
        a = make_scene(name, seed=5).render(SMALL, small_pose, outputs=("color", "depth"))
        b = make_scene(name, seed=5).render(SMALL, small_pose, outputs=("color", "depth"))
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert make_scene(name, seed=5).ground_truth(12.0) == make_scene(name, seed=5).ground_truth(12.0)
        c = make_scene(name, seed=6).render(SMALL, small_pose, outputs=("color",))
        assert np.abs(a.color.astype(int) - c.color.astype(int)).mean() > 0.5, name
        json.dumps(make_scene(name, seed=5).ground_truth(0.0))


def test_bad_names_and_params_are_rejected():
    with pytest.raises(ValueError, match="unknown scene"):
        make_scene("orchid")
    with pytest.raises(ValueError, match="does not take"):
        make_scene("tuber", leaf_count=3)
    with pytest.raises(ValueError, match="n_stems must be an integer"):
        make_scene("stems", n_stems=0)
    with pytest.raises(ValueError, match="pot_height_m must be a positive number"):
        make_scene("potted_plant", pot_height_m=-0.1)
    with pytest.raises(ValueError, match="cooler than the dry"):
        make_scene("canopy", wet_ref_temp_c=30.0, dry_ref_temp_c=20.0)
    with pytest.raises(ValueError, match="unknown render outputs"):
        make_scene("tuber").render(SMALL, np.eye(4), outputs=("colour",))


def test_only_requested_outputs_and_cache(tuber_scene):
    cam, pose = default_camera_for("tuber")
    r = tuber_scene.render(SMALL, pose, outputs=("depth",))
    assert r.depth is not None and r.color is None and r.temperature is None and r.object_id is None
    full = tuber_scene.render(SMALL, pose, outputs=("color", "depth", "object_id", "temperature"))
    again = tuber_scene.render(SMALL, pose, outputs=("color", "depth", "object_id", "temperature"))
    assert again.color is full.color and again.depth is full.depth  # served from the cache
    subset = tuber_scene.render(SMALL, pose, outputs=("object_id",))
    assert subset.object_id is full.object_id and subset.color is None
    with pytest.raises(ValueError):
        full.color[0, 0, 0] = 1  # cached arrays are shared: read-only
    moved = tuber_scene.render(SMALL, pose, turntable_deg=1.0, outputs=("color",))
    assert moved.color is not full.color


def test_bbox_culling_changes_nothing():
    scene = make_scene("potted_plant", seed=2)
    _, pose = default_camera_for("potted_plant")
    args = dict(
        outputs=("color", "depth", "object_id"), background_rgb=scene.background_rgb, lighting=scene.lighting
    )
    culled = render_primitives(scene.primitives, SMALL, pose, turntable_deg=40.0, **args)
    full = render_primitives(scene.primitives, SMALL, pose, turntable_deg=40.0, use_bbox=False, **args)
    np.testing.assert_array_equal(culled.object_id, full.object_id)
    np.testing.assert_array_equal(culled.depth, full.depth)
    np.testing.assert_array_equal(culled.color, full.color)


# --- depth correctness on analytic shapes


def _single(prims) -> Scene:
    return Scene(
        name="test",
        seed=0,
        params={},
        primitives=prims,
        background_rgb=(0.5, 0.5, 0.5),
        ambient_temp_c=20.0,
        truth=lambda scene, deg: {},
    )


def test_depth_of_a_fronto_parallel_plane_and_its_edges():
    cam = PinholeCamera.from_fov(320, 240, 300.0)
    disc = Planar(
        name="disc",
        role="target",
        material=tx.Material("plain", (0.8, 0.8, 0.8)),
        temperature=Temperature(30.0),
        mount="world",
        shape="rect",
        a=0.1,
        b=0.05,
        pose=rigid(translation=(0.0, 0.0, 0.5)),
    )
    r = _single([disc]).render(cam, np.eye(4), outputs=("depth", "object_id", "temperature"))
    hit = r.object_id == 0
    np.testing.assert_allclose(r.depth[hit], 0.5, atol=1e-6)
    assert np.all(r.depth[~hit] == 0)
    # the rectangle spans |x| <= 0.1 m at 0.5 m: u in cx +- 60 px, v in cy +- 30 px
    cols = np.flatnonzero(hit.any(axis=0))
    rows = np.flatnonzero(hit.any(axis=1))
    assert cols[0] == math.ceil(cam.cx - 60) and cols[-1] == math.floor(cam.cx + 60)
    assert rows[0] == math.ceil(cam.cy - 30) and rows[-1] == math.floor(cam.cy + 30)
    np.testing.assert_allclose(r.temperature[hit], 30.0)
    np.testing.assert_allclose(r.temperature[~hit], 20.0)


def test_depth_of_a_sphere_and_its_silhouette():
    cam = PinholeCamera.from_fov(400, 400, 500.0)
    radius, dist = 0.05, 0.6
    ball = Sphere(
        name="ball",
        role="target",
        material=tx.Material("fruit", (0.8, 0.2, 0.1)),
        temperature=Temperature(25.0),
        mount="world",
        radius=radius,
        pose=rigid(translation=(0.0, 0.0, dist)),
    )
    pose = look_at((0.1, -0.2, 0.3), (0.1, -0.2 + dist, 0.3))  # sphere must then sit at +y dist
    ball.pose = rigid(translation=(0.1, -0.2 + dist, 0.3))
    r = _single([ball]).render(cam, pose, outputs=("depth", "object_id"))
    hit = r.object_id == 0
    centre_depth = r.depth[int(round(cam.cy)), int(round(cam.cx))]
    assert centre_depth == pytest.approx(dist - radius, abs=2e-5)  # centre pixel is 0.5 px off axis
    pts = backproject(cam, pose, r.depth, hit)
    dist_to_centre = np.linalg.norm(pts - ball.pose[:3, 3], axis=1)
    np.testing.assert_allclose(dist_to_centre, radius, atol=1e-4)
    # silhouette: a circle of radius f tan(asin(R/D)) around the principal point
    rho = cam.fx * radius / math.sqrt(dist**2 - radius**2)
    assert hit.sum() == pytest.approx(math.pi * rho**2, rel=0.01)
    v, u = np.nonzero(hit)
    r_px = np.hypot(u - cam.cx, v - cam.cy)
    assert r_px.max() <= rho + 1e-9 and r_px.max() > rho - 1.0


# --- the tuber: ground truth vs render, turntable motion


def _tuber_local_residual(tuber, local_pts):
    a, b, c = tuber.axes
    q = local_pts / np.array([a, b, c])
    n = np.linalg.norm(q, axis=1)
    u = q / n[:, None]
    return n - tuber.radius(u[:, 0], u[:, 1], u[:, 2])  # 0 on the surface (scaled units)


def test_tuber_surface_in_the_depth_map_matches_ground_truth_at_every_angle(tuber_scene):
    cam, pose = default_camera_for("tuber")
    tuber = tuber_scene.primitive("tuber")
    for deg in (0.0, 37.0, 200.0):
        r = tuber_scene.render(cam, pose, turntable_deg=deg, outputs=("depth", "object_id"))
        mask = r.object_id == tuber.object_id
        pts = backproject(cam, pose, r.depth, mask)
        to_world = tuber_scene.ground_truth(deg)["tuber"]["local_to_world"]
        to_world = np.array(to_world)
        local = (pts - to_world[:3, 3]) @ to_world[:3, :3]
        resid_m = np.abs(_tuber_local_residual(tuber, local)) * min(tuber.axes)
        assert np.percentile(resid_m, 99.5) < 5e-5, deg  # 50 um: depth is right where the surface is
        # a known surface point facing the camera lands where the depth map says
        eye = -pose[:3, :3].T @ pose[:3, 3]
        to_eye_local = to_world[:3, :3].T @ (eye - to_world[:3, 3])
        u = to_eye_local / np.array(tuber.axes)
        u /= np.linalg.norm(u)
        p_local = np.array(tuber.surface_points(*u))
        p_world = to_world[:3, :3] @ p_local + to_world[:3, 3]
        (uv,), (z,) = project(cam, pose, p_world[None])
        col, row = int(round(uv[0])), int(round(uv[1]))
        assert r.object_id[row, col] == tuber.object_id
        assert r.depth[row, col] == pytest.approx(z, abs=1e-3)  # within half a pixel of slope


def test_turntable_turns_counter_clockwise_seen_from_above(tuber_scene):
    gt0, gt90 = tuber_scene.ground_truth(0.0)["tuber"], tuber_scene.ground_truth(90.0)["tuber"]
    axis0 = np.array(gt0["local_to_world"])[:3, 0]
    axis90 = np.array(gt90["local_to_world"])[:3, 0]
    np.testing.assert_allclose(axis90, rotation_z(90.0) @ axis0, atol=1e-12)
    assert np.cross(axis0, axis90)[2] > 0.99  # x -> y: counter-clockwise about +z
    cam, pose = default_camera_for("tuber")
    m0 = tuber_scene.render(cam, pose, 0.0, outputs=("object_id",)).object_id
    m90 = tuber_scene.render(cam, pose, 90.0, outputs=("object_id",)).object_id
    assert (m0 != m90).sum() > 1000


def test_texture_moves_with_the_surface(tuber_scene):
    """A surface point keeps its colour when the table turns: what SfM needs."""
    cam, pose = default_camera_for("tuber")
    tuber = tuber_scene.primitive("tuber")
    a = tuber_scene.render(cam, pose, 0.0, outputs=("color", "depth", "object_id"))
    b = tuber_scene.render(cam, pose, 8.0, outputs=("color", "depth", "object_id"))
    mask = a.object_id == tuber.object_id
    mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    pts = backproject(cam, pose, a.depth, mask) @ rotation_z(8.0).T
    uv, z = project(cam, pose, pts)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    visible = np.abs(b.depth[vi, ui] - z) < 5e-4
    assert visible.mean() > 0.8
    gray_a = cv2.cvtColor(a.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gray_b = cv2.cvtColor(b.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    src = gray_a[mask][visible]
    mapped = cv2.remap(
        gray_b,
        uv[visible, 0].astype(np.float32)[None],
        uv[visible, 1].astype(np.float32)[None],
        cv2.INTER_LINEAR,
    )[0]
    corr = np.corrcoef(src, mapped)[0, 1]
    assert corr > 0.85, corr  # residual differences: re-sampling and the change of shading


def _tuber_mesh(tuber, n_t: int = 400, n_p: int = 800):
    """A dense latitude-longitude triangle mesh of the tuber surface (local frame)."""
    theta = np.linspace(0.0, math.pi, n_t + 1)
    phi = np.linspace(0.0, 2 * math.pi, n_p, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)
    verts = np.stack(tuber.surface_points(u[..., 0], u[..., 1], u[..., 2]), axis=-1)
    p00, p01 = verts[:-1], np.roll(verts[:-1], -1, axis=1)
    p10, p11 = verts[1:], np.roll(verts[1:], -1, axis=1)
    return verts, [(p00, p10, p11), (p00, p11, p01)]


def test_tuber_volume_and_area_against_a_dense_mesh(tuber_scene):
    tuber = tuber_scene.primitive("tuber")
    gt = tuber_scene.ground_truth()["tuber"]
    verts, tris = _tuber_mesh(tuber)
    area = sum(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1).sum() for a, b, c in tris)
    volume = sum(np.einsum("...i,...i", a, np.cross(b, c)).sum() / 6.0 for a, b, c in tris)
    assert gt["volume_m3"] == pytest.approx(volume, rel=5e-3)
    assert gt["surface_area_m2"] == pytest.approx(area, rel=5e-3)
    # and the bumps matter: the perturbed shape is not the plain ellipsoid
    a_, b_, c_ = gt["semi_axes_m"]
    assert abs(gt["volume_m3"] / (4 / 3 * math.pi * a_ * b_ * c_) - 1) > 0.01
    lengths = gt["axis_lengths_m"]
    assert lengths[0] >= lengths[1] >= lengths[2] and 0.06 < lengths[0] < 0.12
    assert np.max(verts[..., 2]) > 0  # sanity: a real surface


def test_tuber_rests_on_the_table(tuber_scene):
    cam, pose = default_camera_for("tuber")
    tuber = tuber_scene.primitive("tuber")
    dirs = np.random.default_rng(1).standard_normal((50000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    local = np.stack(tuber.surface_points(dirs[:, 0], dirs[:, 1], dirs[:, 2]), axis=1)
    world = local @ tuber.pose[:3, :3].T + tuber.pose[:3, 3]
    assert world[:, 2].min() == pytest.approx(0.0, abs=2e-4)


# --- colour rules, features, exposure, noise


def test_tuber_mask_colour_rule_b_star(tuber_scene):
    cam, pose = default_camera_for("tuber")
    r = tuber_scene.render(cam, pose, 20.0, outputs=("color", "object_id"))
    b_star = cv2.cvtColor(r.color, cv2.COLOR_RGB2Lab)[..., 2].astype(int) - 128
    tuber = tuber_scene.mask(r.object_id, "tuber")
    assert tuber.sum() > 10000
    assert np.mean(b_star[tuber] > 15) > 0.999
    assert np.all(b_star[~tuber] < 5)


def test_plant_parts_are_green_and_nothing_else_is():
    scene = make_scene("potted_plant", seed=4)
    cam, pose = default_camera_for("potted_plant")
    r = scene.render(cam, pose, 75.0, outputs=("color", "object_id"))
    hsv = cv2.cvtColor(r.color, cv2.COLOR_RGB2HSV)
    hue, sat = hsv[..., 0], hsv[..., 1]
    plant = scene.mask(r.object_id, "leaf", "stem")
    assert plant.sum() > 3000
    assert np.mean((hue[plant] >= 35) & (hue[plant] <= 100)) > 0.999
    others = ~plant & (sat > 20)  # pot, soil (grey table and light box have no hue)
    assert others.sum() > 3000
    assert np.mean((hue[others] >= 35) & (hue[others] <= 100)) < 0.001


def test_sift_matches_across_a_turn_agree_with_the_true_motion(tuber_scene):
    """Texture gives many SIFT features and their matches follow the table's rotation (what SfM needs)."""
    cam, pose = default_camera_for("tuber")
    tuber_id = tuber_scene.primitive("tuber").object_id
    sift = cv2.SIFT_create()
    views = []
    for deg in (0.0, 10.0):
        r = tuber_scene.render(cam, pose, deg, outputs=("color", "depth", "object_id"))
        mask = (r.object_id == tuber_id).astype(np.uint8) * 255
        views.append((r, *sift.detectAndCompute(cv2.cvtColor(r.color, cv2.COLOR_RGB2GRAY), mask)))
    (r0, k0, d0), (_, k1, d1) = views
    assert len(k0) > 400 and len(k1) > 400
    pairs = [m for m, n in cv2.BFMatcher().knnMatch(d0, d1, k=2) if m.distance < 0.75 * n.distance]
    assert len(pairs) > 150
    p0 = np.array([k0[m.queryIdx].pt for m in pairs])
    p1 = np.array([k1[m.trainIdx].pt for m in pairs])
    # predict where each matched point must be after the turn, from depth and the known rotation
    cols, rows = np.round(p0[:, 0]).astype(int), np.round(p0[:, 1]).astype(int)
    z = r0.depth[rows, cols].astype(float)
    cam_pts = np.stack([(p0[:, 0] - cam.cx) / cam.fx * z, (p0[:, 1] - cam.cy) / cam.fy * z, z], axis=1)
    world = (cam_pts - pose[:3, 3]) @ pose[:3, :3]
    predicted, _ = project(cam, pose, world @ rotation_z(10.0).T)
    err = np.linalg.norm(predicted - p1, axis=1)
    assert np.mean(err < 2.0) > 0.95 and np.median(err) < 0.5


def test_stereo_pair_disparity_matches_depth():
    scene = make_scene("stems", seed=0)
    cam, left = default_camera_for("stems")
    right = right_of(left, 0.038)
    a = scene.render(cam, left, outputs=("depth", "object_id"))
    b = scene.render(cam, right, outputs=("depth", "object_id"))
    stems = scene.mask(a.object_id, "stem")
    rows, cols = np.nonzero(stems)
    pick = np.random.default_rng(0).choice(rows.size, 2000, replace=False)
    rows, cols = rows[pick], cols[pick]
    z = a.depth[rows, cols]
    cols_r = np.round(cols - cam.fx * 0.038 / z).astype(int)
    inside = cols_r >= 0
    same = b.object_id[rows[inside], cols_r[inside]] == a.object_id[rows[inside], cols[inside]]
    assert same.mean() > 0.9  # the rest: occlusions and silhouette pixels
    dz = np.abs(b.depth[rows[inside], cols_r[inside]] - z[inside])[same]
    assert np.median(dz) < 2e-4


def test_exposure_gain_brightens(tuber_scene):
    cam, pose = default_camera_for("tuber")
    dim = tuber_scene.render(SMALL, pose, exposure_gain=0.5, outputs=("color",)).color.astype(float)
    normal = tuber_scene.render(SMALL, pose, exposure_gain=1.0, outputs=("color",)).color.astype(float)
    assert normal.mean() > 1.6 * dim.mean()
    assert np.all(normal >= dim)


def test_noise_is_seeded_and_optional(tuber_scene):
    _, pose = default_camera_for("tuber")
    clean = tuber_scene.render(SMALL, pose, outputs=("color", "temperature"))
    n1 = tuber_scene.render(SMALL, pose, outputs=("color", "temperature"), noise_seed=1)
    n1b = tuber_scene.render(SMALL, pose, outputs=("color", "temperature"), noise_seed=1)
    n2 = tuber_scene.render(SMALL, pose, outputs=("color", "temperature"), noise_seed=2)
    np.testing.assert_array_equal(n1.color, n1b.color)
    assert not np.array_equal(n1.color, n2.color)
    diff = n1.color.astype(float) - clean.color.astype(float)
    assert 1.0 < diff.std() < 3.0
    assert 0.02 < np.std(n1.temperature - clean.temperature) < 0.1


# --- the other scenes against their ground truth


def test_stems_render_at_their_true_diameters():
    scene = make_scene("stems", seed=1)
    cam, pose = default_camera_for("stems")
    gt = scene.ground_truth()
    r = scene.render(cam, pose, outputs=("depth", "object_id"))
    diameters = [s["diameter_m"] for s in gt["stems"]]
    assert all(0.009 <= d <= 0.035 for d in diameters) and len(diameters) == 5
    for stem in gt["stems"]:
        mask = r.object_id == stem["object_id"]
        assert mask.sum() > 2000, stem["name"]
        pts = backproject(cam, pose, r.depth, mask)
        rel = pts - np.array(stem["axis_point_m"])
        axis = np.array(stem["axis_direction"])
        radial = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        side = np.abs(radial - stem["diameter_m"] / 2) < 2e-4
        assert side.mean() > 0.97, stem["name"]  # the rest: the top cap if in view


def test_fruit_render_on_their_true_spheres():
    scene = make_scene("fruit", seed=2)
    cam, pose = default_camera_for("fruit")
    gt = scene.ground_truth()["fruit"]
    assert gt["count"] == 7 and all(0.03 <= d <= 0.07 for d in gt["diameters_m"])
    r = scene.render(cam, pose, outputs=("depth", "object_id"))
    seen = 0
    for oid, centre, radius in zip(gt["object_ids"], gt["centres_m"], gt["radii_m"], strict=True):
        mask = r.object_id == oid
        if mask.sum() < 50:
            continue
        seen += 1
        pts = backproject(cam, pose, r.depth, mask)
        np.testing.assert_allclose(np.linalg.norm(pts - np.array(centre), axis=1), radius, atol=1e-4)
    assert seen >= 5


def test_potted_plant_ground_truth_is_consistent_with_the_render():
    scene = make_scene("potted_plant", seed=0)
    gt = scene.ground_truth()
    plant, pot = gt["plant"], gt["pot"]
    assert 0.15 <= plant["height_above_rim_m"] <= 0.25
    assert pot["top_diameter_m"] == pytest.approx(0.12) and pot["height_m"] == pytest.approx(0.10)
    assert plant["height_above_turntable_m"] == pytest.approx(plant["height_above_rim_m"] + 0.10)
    cam, pose = default_camera_for("potted_plant")
    tops, spans = [], []
    for deg in (0.0, 60.0, 120.0):
        r = scene.render(cam, pose, deg, outputs=("depth", "object_id"))
        pts = backproject(cam, pose, r.depth, scene.mask(r.object_id, "leaf", "stem"))
        tops.append(pts[:, 2].max())
        spans.append(np.ptp(pts[:, 0]))
    assert max(tops) <= plant["height_above_turntable_m"] + 1e-4
    assert max(tops) > plant["height_above_turntable_m"] - 0.01
    assert max(spans) <= plant["width_m"] + 1e-4


def test_canopy_temperatures_from_a_thermal_camera():
    scene = make_scene("canopy", seed=0, air_temp_c=26.0)
    gt = scene.ground_truth()["canopy"]
    assert gt["wet_ref_temp_c"] < gt["canopy_mean_temp_c"] < gt["dry_ref_temp_c"]
    assert gt["air_temp_c"] == 26.0
    thermal = PinholeCamera.from_hfov_deg(384, 288, 50.0)
    pose = look_at((0.0, 0.05, 1.1), (0.0, 0.05, 0.0), up=(0.0, 1.0, 0.0))
    r = scene.render(thermal, pose, outputs=("temperature", "object_id"))
    temp, ids = r.temperature, r.object_id
    wet, dry = ids == gt["wet_ref_object_id"], ids == gt["dry_ref_object_id"]
    assert wet.sum() > 100 and dry.sum() > 100
    np.testing.assert_allclose(temp[wet], gt["wet_ref_temp_c"], atol=1e-4)
    np.testing.assert_allclose(temp[dry], gt["dry_ref_temp_c"], atol=1e-4)
    assert temp[wet].max() < temp[ids >= 0].min() + 1e-4  # wet reference is the coolest surface
    assert temp[dry].min() > temp[ids >= 0].max() - 1e-4  # dry reference the hottest
    leaves = scene.mask(ids, "leaf")
    soil = scene.mask(ids, "soil")
    assert temp[leaves].max() < temp[soil].min()  # transpiring leaves are cooler than any soil
    by_id = {leaf["object_id"]: leaf["temperature_c"] for leaf in gt["leaves"]}
    for oid, truth in list(by_id.items())[:12]:
        px = temp[ids == oid]
        if px.size > 200:
            assert abs(px.mean() - truth) < 0.35  # a zero-mean gradient, partly hidden


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_odd_poses_render_without_error(name):
    scene = make_scene(name, seed=0)
    poses = [
        look_at((0.0, -0.5, 0.3), (0.0, -1.5, 0.8)),  # looking away from everything
        look_at((0.0, 0.0, -0.3), (0.0, 0.0, -1.0)),  # under the table, looking down
        look_at((0.0, 0.0, 0.02), (0.3, 0.0, 0.02)),  # from inside the tuber / pot
        look_at((0.001, 0.0, 2.0), (0.0, 0.0, 0.0)),  # straight down from high above
    ]
    for pose in poses:
        r = scene.render(SMALL, pose, outputs=("color", "depth", "temperature", "object_id"))
        assert r.color.shape == (240, 320, 3) and r.color.dtype == np.uint8
        assert r.depth.dtype == np.float32 and np.all(r.depth >= 0) and np.all(np.isfinite(r.depth))
        assert np.all((r.depth > 0) == (r.object_id >= 0))
        assert np.all(np.isfinite(r.temperature))


def test_surface_samples_lie_on_the_true_surfaces(tuber_scene):
    tuber = tuber_scene.primitive("tuber")
    pts = tuber_scene.sample_surface("tuber", n=20000, turntable_deg=33.0)
    to_world = np.array(tuber_scene.ground_truth(33.0)["tuber"]["local_to_world"])
    local = (pts - to_world[:3, 3]) @ to_world[:3, :3]
    assert np.abs(_tuber_local_residual(tuber, local)).max() < 1e-9
    # uniform by area: the share of samples with |local x| > 0.03 m matches that share of the mesh area
    # (sampling by solid angle instead would be ~6 points too high)
    _, tris = _tuber_mesh(tuber, 200, 400)
    tri_area = [0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1) for a, b, c in tris]
    tri_x = [(a[..., 0] + b[..., 0] + c[..., 0]) / 3 for a, b, c in tris]
    area_share = sum(ar[np.abs(x) > 0.03].sum() for ar, x in zip(tri_area, tri_x, strict=True)) / sum(
        ar.sum() for ar in tri_area
    )
    assert np.mean(np.abs(local[:, 0]) > 0.03) == pytest.approx(area_share, abs=0.015)
    scene = make_scene("potted_plant", seed=1)
    pot = scene.primitive("pot")
    pot_pts = scene.sample_surface("pot", n=20000, seed=2)
    lower = np.mean(pot_pts[:, 2] < pot.height / 2)
    r_mid = (pot.r0 + pot.r1) / 2
    expected = (pot.r0 + r_mid) / (pot.r0 + 2 * r_mid + pot.r1)  # frustum strip areas
    assert lower == pytest.approx(expected, abs=0.015)
    stems = make_scene("stems", seed=0)
    gt = stems.ground_truth()["stems"][0]
    stem_pts = stems.sample_surface("stem", n=20000)
    rel = stem_pts - np.array(gt["axis_point_m"])
    axis = np.array(gt["axis_direction"])
    radial = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    assert np.sum(np.abs(radial - gt["diameter_m"] / 2) < 1e-9) > 1000  # samples of stem 0's side
    with pytest.raises(ValueError, match="no objects with roles"):
        stems.sample_surface("tuber")
