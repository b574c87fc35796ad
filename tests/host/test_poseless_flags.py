"""The flags of a pose-less turntable run judged on evidence: the rig adjusted on the tracks
(host.sfm.rig_adjust.rig_adjustment_problems) and the sparse points the images refute
(host.turntable_poseless.drop_refuted_points), in place of notes that fired on every run."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from host.sfm import turntable_cam_from_table
from host.sfm.rig_adjust import (
    MAX_TRACK_INLIER_RMS_PX,
    MIN_TRACK_SHARE_WITHIN_2PX,
    rig_adjustment_problems,
)
from host.turntable_masks import project
from host.turntable_poseless import MAX_POSELESS_REFUTED_SHARE, drop_refuted_points
from tests.host.test_turntable_table import MATRIX, TRUE, _rig

SHAPE = (360, 640)
LIGHT_BOX = (235, 235, 230)
OBJECT = (60, 120, 40)


def test_a_rig_the_tracks_support_raises_nothing():
    figures = {"within_2px_after": 0.8, "rms_after_px": 0.5}
    assert rig_adjustment_problems(figures) == []


def test_a_rig_most_tracks_miss_or_fit_loosely_is_flagged_with_its_figures():
    weak = rig_adjustment_problems(
        {"within_2px_after": MIN_TRACK_SHARE_WITHIN_2PX - 0.1, "rms_after_px": 0.5}
    )
    assert len(weak) == 1 and "40%" in weak[0] and "weakly supported" in weak[0]
    loose = rig_adjustment_problems({"within_2px_after": 0.8, "rms_after_px": MAX_TRACK_INLIER_RMS_PX + 0.3})
    assert len(loose) == 1 and "1.20 px" in loose[0]
    assert len(rig_adjustment_problems({})) == 2  # no figures: no evidence, both flagged


def _views_and_points(wrong: int, right: int = 60, seed: int = 1):
    """Views of a rig with the object a green column on the axis (its outline the scene mask), the
    rest the light box; ``right`` points inside the column, ``wrong`` ones beside it (off the object
    in every view, as a wrong match that fitted only its own two rays)."""
    rng = np.random.default_rng(seed)
    rig = _rig(TRUE)
    z = -0.2
    on_object = np.column_stack([rng.uniform(-0.02, 0.02, (right, 2)), rng.uniform(z, z + 0.1, right)])
    beside = np.column_stack(
        [rng.uniform(0.12, 0.16, wrong), np.zeros(wrong), rng.uniform(z, z + 0.1, wrong)]
    )
    column = np.array(
        [
            [r * np.cos(a), r * np.sin(a), h]
            for a in np.linspace(0, 2 * np.pi, 48)
            for r in (0.03,)
            for h in (z, z + 0.12)
        ]
    )
    views, masks, poses = [], {}, {}
    for k in range(8):
        name, angle = f"v{k}", 45.0 * k
        pose = turntable_cam_from_table(rig.cam_from_table_at_zero, angle)
        uv, _ = project(column, pose, MATRIX)
        hull = cv2_hull(uv)
        image = np.empty((*SHAPE, 3), np.uint8)
        image[:] = LIGHT_BOX
        image[hull] = OBJECT
        views.append(SimpleNamespace(name=name, image=image, angle_deg=angle))
        masks[name], poses[name] = hull, pose
    points = np.vstack([on_object, beside])
    sfm = SimpleNamespace(
        points=points,
        colors=np.zeros((len(points), 3), np.uint8),
        cam_from_world=poses,
        intrinsics=SimpleNamespace(matrix=MATRIX),
        notes=[],
        quality=[],
    )
    return sfm, views, masks


def cv2_hull(uv: np.ndarray) -> np.ndarray:
    import cv2

    mask = np.zeros(SHAPE, np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return mask > 0


def test_points_the_light_box_refutes_leave_the_model_and_are_counted():
    sfm, views, masks = _views_and_points(wrong=40)
    kept_before = sfm.points[:60].copy()
    figures = drop_refuted_points(sfm, views, masks)
    assert figures["refuted_points"] == 40 and figures["sparse_points"] == 100
    np.testing.assert_array_equal(sfm.points, kept_before)
    assert len(sfm.colors) == 60
    assert "40 of 100 sparse points (40%)" in sfm.notes[0] and "dropped" in sfm.notes[0]
    assert sfm.quality == []  # below the pose-less limit: the rig stands on the rest


def test_a_model_the_light_box_mostly_refutes_is_flagged():
    sfm, views, masks = _views_and_points(wrong=200, right=40)
    figures = drop_refuted_points(sfm, views, masks)
    assert figures["refuted_share"] > MAX_POSELESS_REFUTED_SHARE
    assert len(sfm.quality) == 1 and "mostly refute" in sfm.quality[0] and "83%" in sfm.quality[0]
    assert len(sfm.points) == 40


class _FakeModel:
    """The few calls ``_check_registration`` makes of a pycolmap model."""

    def __init__(self, names: list[str], points: int):
        self.images = {i: SimpleNamespace(name=n) for i, n in enumerate(names)}
        self._points = points

    def reg_image_ids(self):
        return list(self.images)

    def num_points3D(self):
        return self._points

    def compute_mean_reprojection_error(self):
        return 0.6


def _registration_state(points: int, on_rig: bool):
    from host.sfm import SfmOptions

    names = [f"v{k}" for k in range(24)]
    return SimpleNamespace(
        model=_FakeModel(names, points),
        names=names,
        mode="angles",
        options=SfmOptions(),
        log=SimpleNamespace(info=lambda *a, **k: None),
        quality=[],
        rig_adjustment={"within_2px_after": 0.9, "rms_after_px": 0.5} if on_rig else {},
    )


def test_a_pose_less_model_on_its_adjusted_rig_with_few_points_is_kept_and_flagged():
    import pytest

    from agent.errors import ReconstructionError
    from host.sfm.pipeline import _check_registration

    state = _registration_state(47, on_rig=True)
    _check_registration(state)
    assert len(state.quality) == 1 and "only 47 3D points" in state.quality[0]
    with pytest.raises(ReconstructionError, match="only 47 3D points"):
        _check_registration(_registration_state(47, on_rig=False))  # posed: as before
    with pytest.raises(ReconstructionError, match="only 20 3D points"):
        _check_registration(_registration_state(20, on_rig=True))


def _rim_run(rim_z: float, radius: float):
    """(sfm, scene masks, table, options) for ``_scale_from_rim`` with the rim fit given."""
    from host.scale import ScalePrior
    from host.turntable import TurntableOptions
    from host.turntable_masks import TableTop
    from host.turntable_table import RimFit

    sfm = SimpleNamespace(
        cam_from_world={"v0": np.eye(4)}, turntable_rig=None, intrinsics=SimpleNamespace(matrix=MATRIX)
    )
    table = TableTop(-0.3, 0.12, 1.0)
    options = TurntableOptions(scale_prior=ScalePrior(pot_diameter_m=0.12, pot_height_m=0.1))
    return sfm, {"v0": np.ones(SHAPE, bool)}, table, options, RimFit(rim_z, radius, 0.8, 0.4)


def test_a_rim_circle_whose_height_and_diameter_disagree_is_refused(monkeypatch):
    import pytest

    import host.turntable_poseless as poseless
    from agent.errors import ReconstructionError

    # a pot 0.12 m wide, 0.1 m high at 1.25 model units a metre: rim 0.075 wide, 0.0625 above the table
    sfm, masks, table, options, rim = _rim_run(-0.3 + 0.0625, 0.0375 * 1.005)
    monkeypatch.setattr(poseless, "fit_rim", lambda *a, **k: rim)
    estimate, _, pot = poseless._scale_from_rim(sfm, masks, table, options)
    assert estimate.spread < 0.01 and pot.top_diameter == pytest.approx(0.12)
    sfm, masks, table, options, wrong = _rim_run(-0.3 + 0.0625, 0.0375 * 0.7)  # another circle
    monkeypatch.setattr(poseless, "fit_rim", lambda *a, **k: wrong)
    with pytest.raises(ReconstructionError, match=r"no rim circle fits it: .* scales \d+% apart"):
        poseless._scale_from_rim(sfm, masks, table, options)


def _final_poses_steps(monkeypatch, source: str) -> list[str]:
    """The pose-less steps host.turntable._masks_on_final_poses takes on a rig from ``source``."""
    import host.turntable as turntable

    steps: list[str] = []
    monkeypatch.setattr(turntable, "refine_rig", lambda *a, **k: steps.append("refine"))
    monkeypatch.setattr(turntable, "fit_table", lambda *a, **k: steps.append("table"))
    monkeypatch.setattr(turntable, "drop_refuted_points", lambda *a, **k: steps.append("drop"))
    monkeypatch.setattr(turntable, "_object_masks", lambda *a, **k: ({}, SimpleNamespace(problems=[])))
    sfm = SimpleNamespace(turntable_rig=SimpleNamespace(source=source))
    turntable._masks_on_final_poses([], {}, sfm, "plant", posed=False)
    return steps


def test_a_complete_free_sweep_gets_its_table_fitted_and_its_refuted_points_dropped(monkeypatch):
    # seed 3110 maps freely: without the table fit its pot, 17 mm off the axis, was looked for in the
    # unclipped hull and not found (refused); on the fitted table +0.43 %, heights +1.38 / +0.71 mm
    assert _final_poses_steps(monkeypatch, "free_model") == ["table", "drop"]
    assert _final_poses_steps(monkeypatch, "tracks") == ["refine", "table", "drop"]
