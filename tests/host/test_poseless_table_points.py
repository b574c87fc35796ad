"""The pose-less table is judged and started on the sparse points the light box does not refute
(host.turntable_poseless.fit_table): wrong matches lie anywhere, below the table too, and made the
true table look like a pot's rim with the object under it (fresh seed 3081: refitted 3.8 deg off, the
scale -2.4 %)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import host.turntable_poseless as poseless
from host.sfm import turntable_cam_from_table
from host.turntable_masks import TableTop, project
from tests.host.test_turntable_table import MATRIX, RADIUS, RIM_RADIUS, TRUE, Z, _drawn_table, _rig


def _picture(region: np.ndarray, rig) -> np.ndarray:
    """The drawn table in colour: its top lighter than its side (the edge between them is what the
    fit's near half follows), the pot on it, the light box round it."""
    ring = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    top = np.column_stack([RADIUS * np.cos(ring), RADIUS * np.sin(ring), np.full_like(ring, Z)])
    uv, _ = project(top, rig.cam_from_table_at_zero, MATRIX)
    grey = np.where(region, 60, 220).astype(np.uint8)
    lit = np.zeros_like(grey)
    cv2.fillPoly(lit, [np.round(uv).astype(np.int32)], 1)
    grey[(lit > 0) & region] = 110
    return np.repeat(grey[..., None], 3, axis=2)


def _scene(wrong: int, right: int = 120, seed: int = 5):
    """Eight views of the drawn table and its pot (the same picture in each: both turn into
    themselves), ``right`` sparse points on the pot and ``wrong`` ones under the table's near edge,
    on the empty light box wherever they are seen from."""
    rng = np.random.default_rng(seed)
    region, _ = _drawn_table(pot=True)
    rig = _rig(TRUE)
    image = _picture(region, rig)
    angle = rng.uniform(0, 2 * math.pi, right)
    radius = rng.uniform(0.0, 0.7 * RIM_RADIUS, right)
    on_pot = np.column_stack(
        [radius * np.cos(angle), radius * np.sin(angle), Z + rng.uniform(0.005, 0.07, right)]
    )
    angle = rng.uniform(0, 2 * math.pi, wrong)
    below = np.column_stack([0.16 * np.cos(angle), 0.16 * np.sin(angle), Z - rng.uniform(0.03, 0.06, wrong)])
    views, masks, poses = [], {}, {}
    for k in range(8):
        name = f"v{k}"
        poses[name] = turntable_cam_from_table(rig.cam_from_table_at_zero, 45.0 * k)
        views.append(SimpleNamespace(name=name, image=image, angle_deg=45.0 * k))
        masks[name] = region
    sfm = SimpleNamespace(
        points=np.vstack([on_pot, below]),
        cam_from_world=poses,
        turntable_rig=rig,
        intrinsics=SimpleNamespace(matrix=MATRIX),
    )
    return sfm, views, masks


def test_wrong_matches_under_the_table_do_not_refuse_the_true_table(monkeypatch):
    sfm, views, masks = _scene(wrong=60)
    seen = project(sfm.points[120:], sfm.cam_from_world["v0"], MATRIX)[0]
    assert np.all(seen[:, 1] > 0)  # the wrong points are in the frame (on the light box in some view)
    share_of_all = float(np.mean(sfm.points[:, 2] < Z - 0.005))
    assert share_of_all > poseless.MAX_POINTS_BELOW_TABLE  # all points judged, the table looked wrong
    start = TableTop(1.03 * Z, 0.97 * RADIUS, 1.0)
    monkeypatch.setattr(poseless, "find_table", lambda *a, **k: start)
    table = poseless.fit_table(sfm, views, masks)
    assert table is not None
    assert table.fit_summary["points_below_share"] == 0.0
    assert table.fit_summary["points_judged"] == 120  # the 60 under the table refuted
    assert table.z == pytest.approx(Z, rel=0.02) and table.radius == pytest.approx(RADIUS, rel=0.03)
