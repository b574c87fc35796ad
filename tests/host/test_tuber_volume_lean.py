"""Where the tuber's volume leaned negative (issue 15), stage by stage: the simulator's silhouettes were
tight where rays graze the skin, and the marching-cubes mesh cuts the chords of a hull's ridges; the
volume now comes from the hull's field (host.dense.field_volume) and the renderer samples its rays
finely enough (agent.drivers.sim.render.BumpyEllipsoid.ray_samples)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from agent.drivers.sim import texture as tx
from agent.drivers.sim.render import BumpyEllipsoid, Temperature
from host.dense import HullGrid, field_volume, mesh_volume
from host.mesh import marching_cubes


def _box_field(side: float, spacing: float) -> HullGrid:
    """The field of a cube turned off the grid's axes: the smallest distance to its six faces, a
    solid with ridges as a visual hull has them where two views' cones meet."""
    rotation = cv2.Rodrigues(np.array([0.3, 0.5, 0.2]))[0]
    axis = np.arange(-side, side + spacing / 2, spacing)
    origin = np.full(3, -side + 0.31 * spacing)
    nodes = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) + origin + side
    field = (side / 2 - np.abs(nodes @ rotation)).min(axis=1).reshape((len(axis),) * 3)
    return HullGrid(origin, spacing, field.astype(np.float32))


def test_the_field_volume_of_a_ridged_solid_is_closer_than_its_mesh():
    side = 0.04
    grid = _box_field(side, 0.001)
    exact = side**3
    mesh_error = mesh_volume(*marching_cubes(grid.field, grid.origin, grid.spacing)) / exact - 1
    field_error = field_volume(grid) / exact - 1
    assert mesh_error < -0.0008  # the mesh cuts the ridges' chords: below the solid (-0.13 %)
    assert abs(field_error) < 0.001 and abs(field_error) < 0.6 * abs(mesh_error), (field_error, mesh_error)


def _tuber() -> BumpyEllipsoid:
    return BumpyEllipsoid(
        name="tuber",
        role="tuber",
        material=tx.Material("plain", (0.7, 0.6, 0.4)),
        temperature=Temperature(20.0),
        axes=(0.045, 0.03, 0.025),
        bump_amplitudes=(0.12, -0.04),
        bump_kappas=(4.0, 6.0),
        bump_centres=((0.0, 0.6, 0.8), (0.8, 0.0, -0.6)),
    )


def _hits(body: BumpyEllipsoid, eye: np.ndarray, directions: np.ndarray) -> np.ndarray:
    return np.isfinite(body.intersect(eye, *directions.T))


def test_rays_that_graze_the_simulated_tuber_still_meet_it():
    body = _tuber()
    eye = np.array([0.0, -0.30, 0.18])
    # a fan of rays across the tuber's outline, a hundredth of a milliradian apart
    target = np.array([0.0, 0.0, 0.0])
    forward = (target - eye) / np.linalg.norm(target - eye)
    side = np.cross(forward, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, forward)
    a, b = np.meshgrid(np.linspace(-0.2, 0.2, 161), np.linspace(-0.2, 0.2, 161))
    directions = forward + a.reshape(-1, 1) * side + b.reshape(-1, 1) * up
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    truth = _hits(dataclasses.replace(body, ray_samples=600), eye, directions)
    default = _hits(body, eye, directions)
    coarse = _hits(dataclasses.replace(body, ray_samples=12), eye, directions)
    assert not (default & ~truth).any()  # a hit is never invented
    missed, missed_coarse = int((truth & ~default).sum()), int((truth & ~coarse).sum())
    assert missed_coarse > 0, "the test no longer has grazing rays"
    assert missed <= 0.25 * missed_coarse, (missed, missed_coarse)


def _closure_quality(doubt_m: float, resting: bool) -> list[str]:
    from host.turntable import TurntableOptions
    from host.turntable_checks import _check_closure

    quality: list[str] = []
    closure = {"closed": True, "resting": resting, "depth_m": 0.003, "doubt_m": doubt_m}
    _check_closure(closure, TurntableOptions(), quality)
    return quality


def test_the_closure_fits_disagreeing_flag_a_held_tuber_not_a_resting_one():
    # held above the table the second fit moves the unseen bottom itself: its thickness is uncertain
    assert any("thickness is uncertain" in line for line in _closure_quality(0.0015, resting=False))
    # resting, the table fixes the lowest point: good resting tubers read 1.2-3.5 mm on the commanded
    # poses (3240: 3.48 mm at -0.07 %) and 3256, cut into, 0.0: the disagreement is no evidence there
    # (masks cut into a side are host.turntable_checks.check_carved_silhouettes's)
    assert _closure_quality(0.0035, resting=True) == []
    assert _closure_quality(0.00058, resting=True) == []
