"""``host sfm`` on plain folders: it says when it is wrong (trustworthy, quality, checks) and why it
failed (image sizes, matching order, masks), on the Middlebury temple ring."""

from __future__ import annotations

import json
import random
import shutil

import cv2
import numpy as np
import pytest

import host.sfm as sfm
from agent.errors import ReconstructionError
from host.__main__ import main
from host.files.schemas import validate
from host.sfm import camera_centre, load_middlebury_cameras


@pytest.fixture(scope="module")
def temple(shared_data):
    folder = shared_data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)
    k = calibrations[names[0]]
    return folder, names, truth, k


@pytest.fixture(scope="module")
def shuffled(temple, tmp_path_factory):
    """The temple views renamed out of angle order, with their ring angles in a CSV."""
    folder, names, truth, _ = temple
    out = tmp_path_factory.mktemp("shuffled")
    centres = np.array([camera_centre(truth[n]) for n in names])
    centred = centres - centres.mean(axis=0)
    _, _, axes = np.linalg.svd(centred)
    angles = np.degrees(np.arctan2(centred @ axes[1], centred @ axes[0])) % 360
    order = list(range(len(names)))
    random.Random(3).shuffle(order)
    rows = []
    (out / "images").mkdir()
    for new, index in enumerate(order):
        shutil.copy(folder / names[index], out / "images" / f"view_{new:03d}.png")
        rows.append(f"view_{new:03d}.png,{angles[index]:.3f}")
    (out / "angles.csv").write_text("image,angle_deg\n" + "\n".join(rows) + "\n")
    return out


def _intrinsics(k, factor: float = 1.0) -> str:
    return f"{k[0, 0] * factor},{k[1, 1] * factor},{k[0, 2]},{k[1, 2]}"


def _summary(out: str) -> dict:
    return json.loads(out[out.index("\n{") + 1 :] if not out.startswith("{") else out)


@pytest.mark.slow
def test_views_out_of_angle_order_register_with_angles_and_a_wrong_focal_is_flagged(
    temple, shuffled, tmp_path, capsys
):
    """One SfM run for both points (the suite's time): names not in angle order register under ring
    matching once the angles are given, and a focal length 1.5x wrong (which still registers every
    view at a sub-pixel reprojection error) is caught by the focal-consistency check."""
    argv = [
        "sfm",
        str(shuffled / "images"),
        "--intrinsics",
        _intrinsics(temple[3], 1.5),
        "--matching",
        "ring",
    ]
    assert main([*argv, "--angles", str(shuffled / "angles.csv"), "--out", str(tmp_path)]) == 0
    summary = _summary(capsys.readouterr().out)
    checks = {c["check"]: c for c in summary["checks"]}
    assert summary["registered"] == 16 and checks["registered_share"]["passed"]
    assert checks["reprojection_px"]["passed"]  # the model looks fine by its residuals...
    assert not checks["focal_consistency"]["passed"] and checks["focal_consistency"]["figure"] < -0.15
    assert not summary["trustworthy"] and any(q.startswith("focal_consistency") for q in summary["quality"])
    assert not summary["metric"]
    validate(json.loads((tmp_path / "sfm_summary.json").read_text()), "sfm_summary", "sfm_summary")


def test_a_ring_failure_without_angles_says_to_give_them(temple, shuffled, monkeypatch, capsys):
    def fails(*_args, **_kwargs):  # what COLMAP gives on this set in name order (8 of 16 registered)
        raise ReconstructionError("sfm/mapping: only 8 of 16 images registered (need 75%)")

    monkeypatch.setattr(sfm, "run_sfm", fails)
    argv = ["sfm", str(shuffled / "images"), "--intrinsics", _intrinsics(temple[3]), "--matching", "ring"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "only 8 of 16" in err and "--angles" in err and "--matching exhaustive" in err
    assert main([*argv, "--angles", str(shuffled / "angles.csv")]) == 2  # ordered: no such hint
    assert "--angles" not in capsys.readouterr().err


def test_mixed_image_sizes_are_named(temple, tmp_path, capsys):
    folder, names, _, k = temple
    for name in names[:4]:
        shutil.copy(folder / name, tmp_path / name)
    cv2.imwrite(str(tmp_path / names[2]), cv2.resize(cv2.imread(str(folder / names[2])), (320, 240)))
    assert main(["sfm", str(tmp_path), "--intrinsics", _intrinsics(k)]) == 2
    err = capsys.readouterr().err
    assert f"{names[2]} is 320x240" in err and "640x480" in err and "blurred" not in err


def test_masks_not_found_name_the_expected_files(temple, tmp_path, capsys):
    folder, names, _, k = temple
    masks = tmp_path / "masks"
    masks.mkdir()
    for name in names[1:]:  # named like the image: found
        cv2.imwrite(str(masks / name), np.full((480, 640), 255, np.uint8))
    assert main(["sfm", str(folder), "--intrinsics", _intrinsics(k), "--masks-dir", str(masks)]) == 2
    err = capsys.readouterr().err
    assert f"1 of 16 image(s), e.g. {names[0]} (looked for {names[0]}, {names[0]}.png" in err
