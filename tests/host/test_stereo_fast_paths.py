"""The stereo speed-ups (issue 21) compute what the plain versions compute: the shifted match, the
large-image path's left strip, the box-filter hole filling, the dense reprojection and the
fixed-point rectification maps, each against a direct reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from host.stereo import (
    StereoParams,
    compute_disparity,
    disparity_to_points,
    evaluate_disparity,
    fill_disparity_holes,
    load_middlebury_scene,
    params_for_range,
    q_from_rectified,
    rectify_pair,
    stereo_maps,
)
from host.stereo.params import _grey, _sgbm_padded


def _plane_pair(disparity_px: int, size: tuple[int, int], seed: int = 3):
    """A textured fronto-parallel plane: imL(x) == imR(x - d) everywhere."""
    rng = np.random.default_rng(seed)
    height, width = size
    coarse = rng.integers(0, 256, (height // 3 + 1, (width + disparity_px) // 3 + 1), np.uint8)
    texture = cv2.resize(coarse, ((width + disparity_px) // 3 * 3 + 3, height), interpolation=cv2.INTER_CUBIC)
    return texture[:, :width].copy(), texture[:, disparity_px : disparity_px + width].copy()


def test_the_shifted_match_keeps_middlebury_accuracy_and_marks_unmatchable_columns(shared_data):
    scene = load_middlebury_scene(shared_data / "middlebury_stereo" / "cones")
    left, right = _grey(scene.left), _grey(scene.right)
    params = params_for_range(scene.left, 20, 64)
    shifted = _sgbm_padded(params, left, right)
    # the reference: the whole minDisparity + numDisparities padding, no shift
    pad = params.min_disparity + params.num_disparities
    padded = [cv2.copyMakeBorder(v, 0, 0, pad, 0, cv2.BORDER_REPLICATE) for v in (left, right)]
    reference = params.matcher().compute(*padded)[:, pad:]
    assert shifted.shape == reference.shape and shifted.dtype == np.int16
    invalid = (params.min_disparity - 1) * 16
    assert (shifted[:, :4] == invalid).all()  # no disparity of the range matches there
    mask = scene.nonocc & (scene.truth >= params.min_disparity)
    ours = evaluate_disparity(shifted / 16.0, shifted > invalid, scene.truth, mask)
    plain = evaluate_disparity(reference / 16.0, reference > invalid, scene.truth, mask)
    assert ours["bad_rate"] <= plain["bad_rate"] + 5e-4 and ours["density"] >= plain["density"] - 1e-3
    assert np.mean(shifted == reference) > 0.97  # the same map but for the left edge's context


def test_the_large_image_path_matches_the_left_strip_from_the_half_size_pair():
    d = 40
    left, right = _plane_pair(d, (720, 1280))  # 0.92 MP: the half-size right view and left strip
    params = StereoParams(min_disparity=0, num_disparities=96, block_size=5)
    assert params.half_right_check(left.size)
    result = compute_disparity(left, right, params, fill=False)
    interior = result.valid[8:-8]
    strip = slice(d + 8, params.max_disparity + 1)  # matchable, but left unmatched by a bare SGBM call
    assert interior[:, strip].mean() > 0.9
    assert interior[:, params.max_disparity + 8 :].mean() > 0.9
    found = result.disparity[8:-8][interior]
    assert np.mean(np.abs(found - d) <= 1.0) > 0.98
    assert not result.valid[:, : d - 8].any()  # x - d outside the right image: nothing to confirm


def _fill_reference(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The definition, pixel by pixel: the mean of the valid pixels in the finest window 3, 7, 15, ...
    (clipped at the border) that holds any."""
    height, width = valid.shape
    out = np.where(valid, disparity, np.nan).astype(np.float64)
    for row, col in zip(*np.nonzero(~valid), strict=True):
        window = 3
        while True:
            half = window // 2
            rows = slice(max(row - half, 0), row + half + 1)
            cols = slice(max(col - half, 0), col + half + 1)
            seen = valid[rows, cols]
            if seen.any():
                out[row, col] = disparity[rows, cols][seen].mean()
                break
            window = 2 * window + 1
    return out.astype(np.float32)


def test_fill_by_distance_and_integrals_equals_the_definition():
    rng = np.random.default_rng(5)
    disparity = (rng.integers(16, 60 * 16, (70, 90)) / 16.0).astype(np.float32)  # 1/16 px steps
    valid = rng.random((70, 90)) > 0.25
    valid[10:60, 20:75] = False  # a wide hole: its centre needs windows past 31
    valid[:, :9] = False  # an edge strip (as SGBM leaves): windows clipped at the border
    valid[:4, :] = False
    filled = fill_disparity_holes(np.where(valid, disparity, np.nan), valid)
    reference = _fill_reference(disparity, valid)
    np.testing.assert_allclose(filled, reference, rtol=1e-6)
    assert np.array_equal(filled[valid], disparity[valid])


def test_holes_beyond_the_largest_window_take_the_mean_of_every_valid_pixel():
    disparity = np.full((40, 50), 10.0, np.float32)
    disparity[:, 25:] = 30.0
    valid = np.ones((40, 50), bool)
    valid[10:30, 15:35] = False  # its centre is 10 px from any valid pixel; max_window 7 reaches 3
    filled = fill_disparity_holes(np.where(valid, disparity, np.nan), valid, max_window=7)
    reference = _fill_reference(disparity, valid)
    near = np.zeros_like(valid)
    near[7:33, 12:38] = True
    near[13:27, 18:32] = False  # the holes within 3 px of a valid pixel
    np.testing.assert_allclose(filled[near & ~valid], reference[near & ~valid], rtol=1e-6)
    assert np.allclose(filled[13:27, 18:32], disparity[valid].mean())


def test_dense_reprojection_equals_opencv_where_it_keeps_points():
    rng = np.random.default_rng(2)
    disparity = rng.uniform(8, 90, (60, 80)).astype(np.float32)
    colours = rng.integers(0, 255, (60, 80, 3), np.uint8)
    q = q_from_rectified(700.0, 39.5, 29.5, 0.06)
    reference = cv2.reprojectImageTo3D(disparity, q)
    for valid in (np.ones((60, 80), bool), rng.random((60, 80)) > 0.2):  # all kept, most kept
        points, rgb, pixels = disparity_to_points(disparity, valid, q, colours, (0.01, 4.0))
        expected = valid & (reference[..., 2] <= 4.0) & (reference[..., 2] >= 0.01)
        assert len(points) == expected.sum() and pixels.dtype == np.int32
        np.testing.assert_allclose(points, reference[pixels[:, 0], pixels[:, 1]], rtol=1e-5)
        assert np.array_equal(rgb, colours[pixels[:, 0], pixels[:, 1]][:, ::-1])


def _tilted_rig(width: int, height: int) -> dict:
    camera = np.array([[800.0, 0, width / 2 - 3], [0, 800.0, height / 2 + 2], [0, 0, 1]])
    dist = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])
    rotation = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    translation = np.array([[-0.06], [0.001], [0.0]])
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        camera, dist, camera, dist, (width, height), rotation, translation
    )
    side = {"K": camera.tolist(), "dist": dist.tolist()}
    return {
        "image_size": [width, height],
        "left": side,
        "right": side,
        **{k: v.tolist() for k, v in (("R1", r1), ("R2", r2), ("P1", p1), ("P2", p2), ("Q", q))},
        "baseline_m": 0.06,
    }


def test_fixed_point_maps_rectify_like_float_maps():
    from host.calibration import rectification_maps

    calibration = _tilted_rig(160, 120)
    rng = np.random.default_rng(4)
    smooth = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), np.uint8), (0, 0), 3)
    fast_left, fast_right = rectify_pair(
        smooth, smooth, calibration, stereo_maps(calibration), grey_right=True
    )
    float_left, float_right = rectify_pair(smooth, smooth, calibration, rectification_maps(calibration))
    assert fast_right.ndim == 2 and fast_left.shape == smooth.shape
    left_error = np.abs(fast_left.astype(int) - float_left.astype(int))  # 1/32 px interpolation steps
    assert left_error.max() <= 4 and left_error.mean() < 0.3
    right_error = np.abs(fast_right.astype(int) - cv2.cvtColor(float_right, cv2.COLOR_BGR2GRAY).astype(int))
    assert right_error.max() <= 4 and right_error.mean() < 0.5


@pytest.mark.parametrize("minimum", [0, 24])
def test_the_edge_strip_and_the_shift_agree_with_the_disparity_they_find(minimum):
    d = minimum + 30
    left, right = _plane_pair(d, (720, 1280), seed=7)
    params = StereoParams(min_disparity=minimum, num_disparities=64, block_size=5)
    result = compute_disparity(left, right, params, fill=True)
    assert np.isfinite(result.filled).all()
    assert np.mean(np.abs(result.filled[8:-8, d + 8 : -8] - d) <= 1.0) > 0.97


@pytest.mark.parametrize("minimum", [-8, 0, 37])
def test_the_fixed_point_median_equals_the_float_median(minimum):
    """The median of the uint16 offsets from the invalid value is the float median of the pixels."""
    from host.stereo.disparity import _filtered

    rng = np.random.default_rng(11)
    params = StereoParams(min_disparity=minimum, num_disparities=64, speckle_size=20)
    invalid = (minimum - 1) * 16
    smooth = cv2.GaussianBlur(rng.uniform(0, 64 * 16, (90, 120)).astype(np.float32), (0, 0), 6)
    fixed = (invalid + 16 + np.round(smooth + rng.normal(0, 6, smooth.shape))).astype(np.int16)
    fixed[rng.random(fixed.shape) < 0.2] = invalid
    valid = fixed > invalid
    disparity, kept = _filtered(fixed, valid, params, fixed.size)
    # the reference: speckles on the int16 map, then the float median where it is a valid disparity
    checked = np.where(valid, fixed, np.int16(invalid)).astype(np.int16)
    cv2.filterSpeckles(checked, invalid, 20, int(params.speckle_range * 16))
    as_float = checked.astype(np.float32) / 16
    median = cv2.medianBlur(as_float, 5)
    expected = np.where(median >= minimum, median, as_float)
    expected[checked <= invalid] = np.nan
    assert np.array_equal(kept, checked > invalid) and kept.mean() > 0.5
    np.testing.assert_array_equal(disparity, expected)
