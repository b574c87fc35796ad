"""The turntable pipeline end to end on simulated runs (rendered into the recorded-run layout) and on
bad sets: blurred views, a missing quarter of the ring, wrong intrinsics, no camera pose."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from agent.errors import ReconstructionError
from host.cloud import read_ply
from host.turntable import TurntableOptions, largest_angle_gap, process_turntable_run, write_simulated_run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("turntable-runs")


@pytest.fixture(scope="module")
def tuber_result(runs):
    # full 1280x720: the top of the tuber is refined by photo-consistency, which needs the detail
    run = write_simulated_run(runs, "tuber", seed=0, views=24)
    return run, process_turntable_run(run)


def test_tuber_traits_match_the_simulated_truth(tuber_result):
    run, summary = tuber_result
    truth = json.loads((run / "frames.jsonl").read_text().splitlines()[0])["ground_truth"]["tuber"]
    traits = summary["traits"]
    assert summary["sfm"]["registered"] == 24
    assert traits["volume_m3"] == pytest.approx(truth["volume_m3"], rel=0.02)
    assert np.allclose(traits["axis_lengths_m"], truth["axis_lengths_m"], atol=0.001)
    assert traits["surface_area_m2"] == pytest.approx(truth["surface_area_m2"], rel=0.05)
    assert 0.9 < traits["convexity"] <= 1.0
    assert summary["quality"] == [] and summary["trustworthy"]
    # the hull on the commanded poses (host.tuber_poses): they explain the tracks as the free ones do
    poses = summary["hull_poses"]
    assert poses["source"] == "commanded", poses["reason"]
    assert poses["commanded_track_rms_px"] < 1.1 * poses["free_track_rms_px"] + 0.05


def test_tuber_products_are_written(tuber_result):
    run, summary = tuber_result
    products = run / "products"
    for name in (
        "traits.csv",
        "traits.json",
        "dense.ply",
        "dense.png",
        "sparse.ply",
        "sparse.png",
        "tuber_mesh.ply",
        "mask_first_view.png",
        "turntable_summary.json",
    ):
        assert (products / name).is_file(), name
    mesh = trimesh.load(products / "tuber_mesh.ply", process=False)
    assert mesh.is_watertight
    cloud = read_ply(products / "dense.ply")
    assert cloud.colors is not None and len(cloud.points) > 1000
    # the dense cloud is metric, in the turntable frame, on the table
    assert cloud.points[:, 2].min() > -0.001 and cloud.points[:, 2].max() < 0.07
    stored = json.loads((products / "traits.json").read_text())
    assert stored["kind"] == "tuber" and stored["volume_m3"] == pytest.approx(summary["traits"]["volume_m3"])


def test_potted_plant_height_within_3mm(runs):
    run = write_simulated_run(runs, "potted_plant", seed=0, views=24, image_scale=0.5)
    summary = process_turntable_run(run)
    truth = json.loads((run / "frames.jsonl").read_text().splitlines()[0])["ground_truth"]
    traits = summary["traits"]
    assert summary["kind"] == "plant"
    assert traits["height_above_turntable_m"] == pytest.approx(
        truth["plant"]["height_above_turntable_m"], abs=0.003
    )
    assert traits["height_above_rim_m"] == pytest.approx(truth["plant"]["height_above_rim_m"], abs=0.003)
    # half-size images: the rim is 1.2 mm a pixel here; at full size the diameter comes within 0.2 mm
    assert traits["pot_top_diameter_m"] == pytest.approx(truth["pot"]["top_diameter_m"], abs=0.005)
    # the learnt masks hold this plant (19 of its ~250,000 true pixels missed over 24 views, edge-on
    # leaves kept; the sparse points on the light box refuted, not held against them): no mask flag
    assert not any(q.startswith("masks:") for q in summary["quality"]), summary["quality"]
    assert summary["masks"]["refuted_points"] > 0 and summary["masks"]["most_grown_px"] <= 6
    # the hull alone carves the sub-pixel leaf tips (11 mm short); their apexes triangulated from the
    # masks' extreme pixels (host.turntable_width) bring the width within 0.3 mm, checked and trusted
    assert traits["width_m"] == pytest.approx(truth["plant"]["width_m"], abs=0.0015)
    assert summary["width"]["hull_width_mm"] < truth["plant"]["width_m"] * 1e3 - 5
    assert not any(q.startswith(("width:", "hull:")) for q in summary["quality"]), summary["quality"]
    assert traits["box_volume_m3"] > traits["convex_hull_volume_m3"] > 0


def test_missing_quarter_of_the_ring_is_flagged(runs):
    # full size: at half size the 18 views of an open ring bend the free model off the priors, which
    # the pipeline refuses (naming the gap) rather than flags
    run = write_simulated_run(runs, "tuber", seed=1, views=24, skip_deg=(90.0, 180.0), run_id="tuber-gap")
    summary = process_turntable_run(run, TurntableOptions(refine_top=False))
    assert summary["largest_gap_deg"] == pytest.approx(105.0)
    assert any(q.startswith("coverage:") for q in summary["quality"])
    assert not summary["trustworthy"]
    assert "coverage:" in json.dumps(json.loads((run / "products" / "traits.json").read_text())["quality"])


def test_wrong_intrinsics_are_refused(runs):
    run = write_simulated_run(
        runs, "tuber", seed=2, views=24, image_scale=0.5, intrinsics_factor=0.7, run_id="tuber-wrong-k"
    )
    with pytest.raises(ReconstructionError, match="sfm/"):
        process_turntable_run(run)


def test_blurred_views_are_refused(runs):
    # 8 views: the refusal is per image (too few SIFT features), so a full ring adds time, not proof
    run = write_simulated_run(
        runs, "tuber", seed=3, views=8, image_scale=0.5, blur_sigma_px=5.0, run_id="tuber-blurred"
    )
    with pytest.raises(ReconstructionError, match="sfm/features"):
        process_turntable_run(run)


def test_run_without_camera_pose_cannot_be_scaled(runs):
    run = write_simulated_run(runs, "tuber", seed=4, views=6, image_scale=0.25, run_id="tuber-no-pose")
    lines = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    for line in lines:
        del line["camera_pose"]
    (run / "frames.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    with pytest.raises(ReconstructionError, match="turntable/scale"):
        process_turntable_run(run)


def test_largest_angle_gap():
    assert largest_angle_gap([0, 90, 180, 270]) == 90
    assert largest_angle_gap([350, 10, 30]) == 320
