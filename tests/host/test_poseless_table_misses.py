"""A pose-less table fit refuted by the silhouettes of what turns: on a rig turned degrees off the
one refined on them, the outlines miss their own hull (host.scale.silhouette_misses), and the table
fit's rig is flagged (host.turntable_poseless._silhouette_miss_ratio)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import host.turntable_poseless as poseless
from host.scale import silhouette_misses
from host.sfm import turntable_cam_from_table
from tests.host.test_turntable_table import MATRIX, TRUE, _rig

ANGLES = {f"v{k:02d}": 15.0 * k for k in range(24)}


def _turning_masks() -> dict[str, np.ndarray]:
    """Masks of a ball and a post standing off the axis, seen on the true rig as the table turns."""
    rng = np.random.default_rng(0)
    ball = rng.normal(size=(600, 3))
    ball = 0.03 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [0.04, 0.0, -0.22]
    post = np.column_stack([np.full(50, -0.03), np.zeros(50), np.linspace(-0.3, -0.2, 50)])
    pose0 = _rig(TRUE).cam_from_table_at_zero
    masks = {}
    for name, angle in ANGLES.items():
        pose = turntable_cam_from_table(pose0, angle)
        mask = np.zeros((360, 640), np.uint8)
        for part, width in ((ball, 1), (post, 8)):
            cam = part @ pose[:3, :3].T + pose[:3, 3]
            uv = np.round(cam[:, :2] / cam[:, 2:3] @ np.diag(MATRIX[[0, 1], [0, 1]]) + MATRIX[:2, 2])
            if width == 1:
                cv2.fillConvexPoly(mask, cv2.convexHull(uv.astype(np.int32)), 1)
            else:
                cv2.polylines(mask, [uv.astype(np.int32)], False, 1, width)
        masks[name] = mask > 0
    return masks


def test_the_outlines_miss_more_on_a_rig_turned_off_the_one_they_fit():
    masks = _turning_masks()
    true, near, turned = (
        _rig(TRUE),
        _rig(TRUE + np.radians([0.2, 0, 0])),
        _rig(TRUE + np.radians([4.0, 0, 0])),
    )
    right, close, off = silhouette_misses([true, near, turned], masks, ANGLES, MATRIX)
    assert off > 1.5 * right  # 3068: 2.21x, the table fit 4.1 deg off the truth
    assert close < 1.2 * right


def _judged(monkeypatch, misses, held):
    sfm = SimpleNamespace(
        turntable_rig=_rig(TRUE), intrinsics=SimpleNamespace(matrix=MATRIX), quality=[], notes=[]
    )
    masks = {n: np.zeros((8, 8), bool) for n in ANGLES}
    fit = SimpleNamespace(rig=_rig(TRUE + np.radians([4.0, 0, 0])))
    monkeypatch.setattr(poseless, "silhouette_misses", lambda rigs, *a, **k: misses)
    monkeypatch.setattr(poseless, "_held_rig_table", lambda *a, **k: held)
    chosen, figures = poseless._judged_by_silhouettes(sfm, fit, None, None, None, masks, ANGLES, None)
    return chosen is fit, figures, sfm


def test_a_table_fit_the_silhouettes_support_stays(monkeypatch):
    kept, figures, sfm = _judged(monkeypatch, [0.000828, 0.000844], None)  # 3081: 1.02x
    assert kept and figures["silhouette_miss_ratio"] < 1.1 and sfm.quality == [] and sfm.notes == []


def test_a_refuted_table_fit_gives_way_to_the_table_on_the_rig_held(monkeypatch):
    held = SimpleNamespace(support=0.885, rms_px=0.516, summary=lambda: {"support": 0.885})  # 3005
    kept, figures, sfm = _judged(monkeypatch, [0.000862, 0.001544], held)
    assert (
        not kept
        and figures["rig_held"]
        and figures["silhouette_miss_ratio"] == pytest.approx(1.7912, abs=1e-3)
    )
    assert sfm.quality == [] and "1.79x" in sfm.notes[0] and "held" in sfm.notes[0]


def test_a_refuted_table_fit_without_a_good_held_one_is_flagged(monkeypatch):
    poor = SimpleNamespace(support=0.3, rms_px=1.4, summary=dict)
    kept, figures, sfm = _judged(monkeypatch, [0.000808, 0.00179], poor)  # 3068: 2.21x
    assert kept and "rig_held" not in figures
    assert len(sfm.quality) == 1 and "2.22x" in sfm.quality[0] and "another circle" in sfm.quality[0]
    kept, _, sfm = _judged(monkeypatch, [0.000808, 0.00179], None)
    assert kept and len(sfm.quality) == 1
