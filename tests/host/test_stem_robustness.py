"""Stems beyond the demo palette: any bark colour, degenerate clusters, self-checks that flag."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.scene import BARK_LOOKS, make_scene
from host.stems import (
    StemFit,
    match_to_truth,
    measure_stems_in_cloud,
    otsu_threshold,
    render_stems_pair,
    stem_quality,
    stereo_of_pair,
    synthetic_stem_scan,
)


@pytest.mark.parametrize(("seed", "bark"), [(7, "grey"), (8, "reddish")])
def test_off_palette_bark_is_found_and_measured(seed, bark):
    """Grey and reddish bark (which the old hue 21-38 rule never saw) on a varied soil: every stem is
    found by geometry, and any stem off by more than 3 mm says so."""
    pair = render_stems_pair(seed, scene_params={"varied": True, "bark_look": bark})
    assert pair["truth"]["look"]["bark"] == bark
    stereo = stereo_of_pair(pair)
    scan = measure_stems_in_cloud(stereo.points, stereo.colors)
    truth = pair["truth"]["stems"]
    matches = match_to_truth([f.centre_m for f in scan.fits], truth, pair["world_to_cam"])
    found = {m["name"] for m in matches if m is not None}
    assert len(found) == len(truth)
    errors = []
    for fit, match in zip(scan.fits, matches, strict=True):
        error = abs(fit.diameter_m - match["diameter_m"])
        errors.append(error)
        assert error <= 0.003 or not fit.trustworthy, (fit.label, error, fit.quality)
        assert set(fit.quality) >= {"arc_coverage_deg", "rms_residual_mm", "points_used"}
    assert np.mean(errors) <= 0.0015


def test_varied_scene_is_reproducible_and_default_unchanged():
    a = make_scene("stems", 3, varied=True).ground_truth()
    b = make_scene("stems", 3, varied=True).ground_truth()
    assert a["stems"] == b["stems"] and a["look"] == b["look"]
    default = make_scene("stems", 0).ground_truth()
    assert default["look"] == {"bark": "olive", "varied": False} and default["stem_count"] == 5
    with pytest.raises(ValueError, match="bark_look"):
        make_scene("stems", 0, varied=True, bark_look="blue")
    assert {"green", "olive", "brown", "reddish", "grey"} <= set(BARK_LOOKS)


def test_otsu_of_a_nearly_constant_sample_does_not_crash():
    """numpy refuses 128 bins over a range of a few ulps ("Too many bins for data range")."""
    values = np.full(500, 0.7) + np.arange(500) * 1e-18
    values[3] = np.nextafter(0.7, 1)
    assert otsu_threshold(values) == pytest.approx(0.7)
    assert otsu_threshold(np.array([np.nan, 0.2, 0.2])) == pytest.approx(0.2)


def _ground(rng, count=20000):
    return np.column_stack(
        [rng.uniform(-0.2, 0.2, count), np.full(count, 0.16), rng.uniform(0.3, 0.6, count)]
    )


def test_degenerate_cluster_is_one_failed_stem_not_a_crash():
    """A flat board standing up (all its points on one plane facing the camera) next to a real stem:
    the board is a failed or flagged stem with its reason, the stem is measured."""
    rng = np.random.default_rng(5)
    stem = synthetic_stem_scan(0.02, rng, attachment=None, outlier_fraction=0.0)
    stem_points = stem["points"][stem["points"][:, 0] < 0.06]
    ys, xs = np.meshgrid(np.linspace(0.02, 0.145, 160), np.linspace(0.10, 0.13, 40))
    board = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.40)])
    points = np.vstack([_ground(rng), stem_points, board])
    scan = measure_stems_in_cloud(points, None)
    good = [f for f in scan.fits if abs(f.centre_m[0] - stem_points[:, 0].mean()) < 0.02]
    assert len(good) == 1 and good[0].diameter_m == pytest.approx(0.02, abs=0.001) and good[0].trustworthy
    board_results = [f for f in scan.fits if f is not good[0]]
    assert all(not f.trustworthy for f in board_results)
    assert scan.failures or board_results  # the board is reported, not silently dropped
    assert all(f["trustworthy"] is False and f["reason"] for f in scan.failures)
    assert not scan.trustworthy


def _fit(**changes) -> StemFit:
    values = dict(
        label="stem0",
        diameter_m=0.02,
        diameter_geometric_m=0.02,
        rms_residual_m=0.0004,
        arc_coverage_deg=170.0,
        band_points=4000,
        points_in=5000,
        points_kept=3500,
        axis=[0.0, -1.0, 0.0],
        centre_m=[0.0, 0.1, 0.4],
        cylindricity_threshold=0.5,
        dropped_slices=0,
        seconds=0.1,
        apparent_diameter_m=0.0188,
        diameter_fit_m=0.02,
        diameter_silhouette_m=0.0201,
        pixels_across=48.0,
    )
    return StemFit(**{**values, **changes})


def test_a_20_mm_stem_read_as_85_mm_is_flagged():
    quality, reasons = stem_quality(_fit())
    assert not reasons and all(check["passed"] for check in quality.values())
    quality, reasons = stem_quality(_fit(diameter_m=0.085, diameter_fit_m=0.085))
    assert not quality["circle_minus_silhouette_mm"]["passed"]
    assert any("circle_minus_silhouette_mm" in reason for reason in reasons)
    _, reasons = stem_quality(_fit(arc_coverage_deg=40.0, points_kept=30))
    assert len(reasons) == 2
