"""The cross-pass stem tie (host.mapping.cross_pass): a pose graph whose return pass is off the outbound
one by a known offset and heading is pulled together by the stems both passes saw (real depth images of
6 mm stems ray-cast from the true poses, the real stem finder, the real Open3D optimiser), and a row whose
stem pairs disagree unevenly is refused and left as it was."""

from __future__ import annotations

import cv2
import numpy as np

from host.mapping.cross_pass import CrossPassOptions, evidence, tie_passes
from host.mapping.odometry import Keyframe, Trajectory
from host.mapping.products import passes_picture
from host.mapping.trajectory_checks import PassCheckOptions, pass_consistency

W, H, F = 320, 240, 200.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
STEM_R, AISLE, CAM_Z = 0.006, 0.9, 0.3


def _camera(x: float, side: int) -> np.ndarray:
    """Camera -> world at (x, side * aisle, 0.3 m) looking across at the row (world z up, row along x)."""
    z_cam = np.array([0.0, -side, 0.0])
    y_cam = np.array([0.0, 0.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([np.cross(y_cam, z_cam), y_cam, z_cam])
    pose[:3, 3] = [x, side * AISLE, CAM_Z]
    return pose


def _depth(pose: np.ndarray, stems_xy: np.ndarray) -> np.ndarray:
    """Depth (mm) of vertical 6 mm stems (0-1 m tall) and the floor seen from ``pose``."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones((H, W))], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    best = np.full((H, W), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = -o[2] / rays[..., 2]
        best = np.where(t_floor > 0, t_floor, best)
        a = rays[..., 0] ** 2 + rays[..., 1] ** 2
        for sx, sy in stems_xy:
            b = 2 * (rays[..., 0] * (o[0] - sx) + rays[..., 1] * (o[1] - sy))
            c = (o[0] - sx) ** 2 + (o[1] - sy) ** 2 - STEM_R**2
            t = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
            z = o[2] + t * rays[..., 2]
            best = np.where((t > 0) & (t < best) & (z >= 0) & (z <= 1.0), t, best)
    depth = best * (np.eye(3)[2] @ (pose[:3, :3].T @ rays.reshape(-1, 3).T)).reshape(H, W)
    return np.where(np.isfinite(depth) & (depth < 1.6), depth * 1000, 0).astype(np.uint16)


def _row(stems_out: np.ndarray, stems_ret: np.ndarray, shift_m: float, turn_deg: float):
    """Keyframes every 10 cm along both aisles, depth from the true poses; the map poses of the return
    pass drifted by ``shift_m`` across the row and ``turn_deg`` of heading about the row's far end (the
    turn, where the drift came in); odometry edges that believe the drift, a weak one over the turn."""
    xs = np.round(np.arange(-3.0, 3.01, 0.1), 3)
    true = [_camera(x, -1) for x in xs] + [_camera(x, 1) for x in xs[::-1]]
    depth = [_depth(p, stems_out if i < len(xs) else stems_ret) for i, p in enumerate(true)]
    a = np.radians(turn_deg)
    drift = np.eye(4)
    drift[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    drift[:3, 3] = np.array([3.0, 0, 0]) - drift[:3, :3] @ [3.0, 0, 0] + [0, shift_m, 0]
    mapped = true[: len(xs)] + [drift @ p for p in true[len(xs) :]]
    colour = np.zeros((H, W, 3), np.uint8)
    kfs = [
        Keyframe(i, 0.5 * i, p, colour, d, 0.1 * i)
        for i, (p, d) in enumerate(zip(mapped, depth, strict=True))
    ]
    edges = []
    for i in range(1, len(kfs)):
        rel = np.linalg.inv(mapped[i - 1]) @ mapped[i]
        weak = i == len(xs)  # the turn round the row's end: what the odometry got wrong
        edges.append((i, i - 1, rel, np.eye(6) * (1e2 if weak else 1e4), False))
    return Trajectory(keyframes=kfs, edges=edges), true


def _stems(rng, n: int = 11) -> np.ndarray:
    x = np.linspace(-2.5, 2.5, n) + rng.uniform(-0.05, 0.05, n)
    return np.column_stack([x, rng.uniform(-0.02, 0.02, n)])


def _error_m(traj: Trajectory, true: list[np.ndarray]) -> float:
    return float(
        np.max([np.linalg.norm(k.pose[:3, 3] - t[:3, 3]) for k, t in zip(traj.keyframes, true, strict=True)])
    )


def test_a_known_cross_pass_offset_is_pulled_together(tmp_path):
    stems = _stems(np.random.default_rng(4))
    traj, true = _row(stems, stems, shift_m=0.04, turn_deg=-0.6)
    passes = PassCheckOptions()
    before = pass_consistency(traj.keyframes, K, np.eye(4), passes)
    assert not before["passed"] and before["half_offset_m"] > 0.02, before
    error_before = _error_m(traj, true)
    check = tie_passes(traj, K, np.eye(4), passes)
    assert check["applied"] and check["passed"], check
    assert check["pairs_used"] >= 9 and check["edges"] > 0
    assert check["half_offset_before_m"] > 0.02 and check["half_offset_after_m"] < 0.005, check
    after = pass_consistency(traj.keyframes, K, np.eye(4), passes)
    assert after["passed"] and after["half_offset_m"] < 0.01, after
    assert _error_m(traj, true) < error_before / 4, (error_before, _error_m(traj, true))
    assert passes_picture(tmp_path / "passes.png", check)  # the per-stem offsets, before and after
    assert cv2.imread(str(tmp_path / "passes.png")).shape[1] == 900


def test_stem_pairs_that_disagree_are_refused_not_forced():
    """The return pass sees stems that are not where the outbound pass saw them, each moved its own way
    (3-6 cm along the row, either sign): no smooth disagreement, no edges, poses untouched."""
    rng = np.random.default_rng(5)
    stems = _stems(rng)
    moved = stems.copy()
    moved[:, 0] += rng.choice([-1, 1], len(stems)) * rng.uniform(0.03, 0.06, len(stems))
    traj, _true = _row(stems, moved, shift_m=0.04, turn_deg=0.0)
    poses = [k.pose.copy() for k in traj.keyframes]
    n_edges = len(traj.edges)
    check = tie_passes(traj, K, np.eye(4), PassCheckOptions())
    assert not check["applied"] and "not tied" in check["note"], check
    assert len(traj.edges) == n_edges
    assert all(np.array_equal(k.pose, p) for k, p in zip(traj.keyframes, poses, strict=True))


def test_evidence_needs_enough_smooth_pairs():
    o = CrossPassOptions()
    x = np.linspace(-3, 3, 10)
    smooth = np.column_stack([0.002 * x, 0.05 - 0.015 * x])
    assert evidence(x, smooth, o, 0.015)["usable"]
    assert not evidence(x[:5], smooth[:5], o, 0.015)["usable"]  # too few stems
    noisy = smooth + np.random.default_rng(0).normal(0, 0.02, smooth.shape)
    out = evidence(x, noisy, o, 0.015)
    assert not out["usable"] and "why" in out
