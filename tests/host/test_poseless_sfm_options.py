"""Which turntable runs have their views' contrast stretched before SIFT (host.turntable's SfM
options): plants, posed or not (a dim pose-less plant found too few matches for its rig: fresh seed
3144 refused with one view pair, 25 pairs stretched), tubers never; only posed plants are
triangulated on their poses."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import host.turntable as turntable
from host.sfm import Intrinsics
from host.turntable import TurntableOptions


def _views(posed: bool) -> list:
    intrinsics = Intrinsics(500.0, 500.0, 320.0, 180.0, 640, 360)
    pose = np.eye(4) if posed else None
    return [SimpleNamespace(name=f"v{k}", angle_deg=15.0 * k, intrinsics=intrinsics, cam_from_world_at_zero=pose)
            for k in range(24)]  # fmt: skip


def _sfm_options(monkeypatch, kind: str, posed: bool):
    seen = {}

    def fake_run_sfm(*args, options, **kwargs):
        seen["options"] = options
        return "model"

    monkeypatch.setattr(turntable, "run_sfm", fake_run_sfm)
    model = turntable._sparse_model(None, _views(posed), {}, posed, TurntableOptions(), [], kind)
    assert model == "model"
    return seen["options"]


@pytest.mark.parametrize(
    ("kind", "posed", "stretched", "on_poses"),
    [("plant", False, True, False), ("plant", True, True, True), ("tuber", False, False, False),
     ("tuber", True, False, False)],
)  # fmt: skip
def test_plants_posed_or_not_are_stretched_and_only_posed_ones_held_on_their_poses(
    monkeypatch, kind, posed, stretched, on_poses
):
    options = _sfm_options(monkeypatch, kind, posed)
    assert options.normalise_contrast is stretched
    assert options.triangulate_known_poses is on_poses
    assert options.matching == "ring" and options.ring_neighbours == 3  # 45 deg of 15 deg steps
