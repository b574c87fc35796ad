"""Issue 17's trust defects: a false pin must never give a trusted registration, a soil clod is not a pin
head, and the volume of a partial view is not inflated by its grid (nor deflated by the unseen rim)."""

from __future__ import annotations

import numpy as np
import pytest

from host.conveyor.measure import traits_of
from host.registration import find_pin, register
from host.registration.checks import surface_noise_m
from tests.conveyor.test_registration import _partial_and_twin

RED = np.array([200, 30, 40], np.uint8)


def _ellipsoid(n: int, axes, rng) -> np.ndarray:
    u = rng.standard_normal((n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.asarray(axes)


def _paint(points, colors, centre, radius, lift=0.0):
    """Colour the points within ``radius`` of ``centre`` red and push them ``lift`` outwards."""
    colors, points = colors.copy(), points.copy()
    near = np.linalg.norm(points - centre, axis=1) < radius
    colors[near] = RED
    out = points[near] / np.linalg.norm(points[near], axis=1, keepdims=True)
    points[near] += out * lift
    return points, colors


def test_a_flat_clod_on_a_curved_tip_is_not_a_pin_but_a_proud_head_is():
    rng = np.random.default_rng(3)
    pts = _ellipsoid(80_000, (0.045, 0.028, 0.022), rng)
    cols = np.clip(rng.normal([190, 160, 110], 6, (len(pts), 3)), 0, 255).astype(np.uint8)
    tip = np.array([0.045, 0.0, 0.0])  # 17 mm radius of curvature there: a plane fit lies ~2 mm low
    clod_pts, clod_cols = _paint(pts, cols, tip, 0.006, lift=0.0004)
    assert find_pin(clod_pts, clod_cols) is None
    top = pts[np.argmax(pts[:, 2])]
    pin_pts, pin_cols = _paint(pts, cols, top, 0.0055, lift=0.0035)
    pin = find_pin(pin_pts, pin_cols)
    assert pin is not None and np.linalg.norm(pin.centre - top) < 0.004 and pin.proud_m > 0.002


def _fake_head(points, colors, at):
    """A proud red disc (a clod the detector takes for a pin head) on the cloud at the point ``at``."""
    centre = points.mean(axis=0)
    moved, cols = _paint(points - centre, colors, at - centre, 0.0055, lift=0.003)
    return moved + centre, cols


def test_a_false_pin_pair_gives_no_trusted_registration():
    """A red clod taken for a pin in both clouds, at places that do not correspond (the top of the
    partial view, the opposite side of the twin): the pin-guided alignment is wrong, and the self-check
    must say so."""
    partial, pc, twin, tc, truth = _partial_and_twin(72, pin=False)
    top = partial[np.argmax(partial[:, 2])]
    partial, pc = _fake_head(partial, pc, top)
    twin_centre = twin.mean(axis=0)
    opposite = 2 * twin_centre - (truth[:3, :3] @ top + truth[:3, 3])
    twin, tc = _fake_head(twin, tc, twin[np.argmin(np.linalg.norm(twin - opposite, axis=1))])
    assert find_pin(partial, pc) is not None and find_pin(twin, tc) is not None
    result = register(partial, pc, twin, tc)
    assert result.pin_used
    assert not result.trustworthy, result.quality
    assert any(r.startswith(("pin_agreement", "geometry_agreement", "rmse_vs_noise")) for r in result.reasons)


def test_surface_noise_is_the_scatter_off_the_surface():
    rng = np.random.default_rng(5)
    pts = _ellipsoid(40_000, (0.04, 0.03, 0.025), rng)
    clean = surface_noise_m(pts)
    noisy = surface_noise_m(pts + rng.normal(0, 0.0004, pts.shape))
    assert clean < 0.00005 and 0.0002 < noisy < 0.0006


def _partial_top(axes, yaw_deg: float, seen_above: float, rng) -> np.ndarray:
    """The upper part (z above ``seen_above`` of the height) of an ellipsoid resting on z = 0, turned
    in plan view, 0.15 mm noise: a fused view whose equator band was not measured."""
    pts = _ellipsoid(200_000, axes, rng)
    yaw = np.radians(yaw_deg)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    pts = pts @ rot.T + [0.0, 0.0, axes[2]]
    keep = pts[:, 2] > seen_above * 2 * axes[2]
    return pts[keep] + rng.normal(0, 0.00015, (keep.sum(), 3))


@pytest.mark.parametrize("yaw", [0.0, 40.0])
def test_volume_of_a_partial_view_is_unbiased(yaw):
    """The footprint grid's corners are not holes (they were: +7 % on a diagonal tuber), and the unseen
    rim is taken from the dome fit (without it: -4 %)."""
    rng = np.random.default_rng(11)
    axes = (0.045, 0.03, 0.024)
    pts = _partial_top(axes, yaw, 0.58, rng)
    traits = traits_of(pts, pts)
    exact = 4 / 3 * np.pi * np.prod(axes) * 1e6
    assert traits["volume_ml"] == pytest.approx(exact, rel=0.03)
    assert traits["footprint_area_mm2"] == pytest.approx(np.pi * axes[0] * axes[1] * 1e6, rel=0.04)
    assert 0 < traits["footprint_from_dome_mm2"] < 0.3 * traits["footprint_area_mm2"]
