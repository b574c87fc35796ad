"""host.sampling.sample_bilinear: exact bilinear values, NaN-safe edges, the border modes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from host.sampling import sample_bilinear


def _by_hand(image: np.ndarray, x: float, y: float) -> float:
    x0, y0 = min(int(np.floor(x)), image.shape[1] - 2), min(int(np.floor(y)), image.shape[0] - 2)
    fx, fy = x - x0, y - y0
    q = image.astype(np.float64)
    return (
        q[y0, x0] * (1 - fx) * (1 - fy)
        + q[y0, x0 + 1] * fx * (1 - fy)
        + q[y0 + 1, x0] * (1 - fx) * fy
        + q[y0 + 1, x0 + 1] * fx * fy
    )


def test_values_match_the_formula_and_opencv():
    rng = np.random.default_rng(3)
    image = rng.normal(25.0, 3.0, (60, 80)).astype(np.float32)
    uv = rng.uniform([0, 0], [79, 59], (500, 2))
    got = sample_bilinear(image, uv)
    want = np.array([_by_hand(image, x, y) for x, y in uv])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    # cv2.remap rounds positions to 1/32 px: close, not equal (why ours is exact)
    remapped = cv2.remap(
        image, uv[:, :1].astype(np.float32), uv[:, 1:].astype(np.float32), cv2.INTER_LINEAR
    ).ravel()
    assert np.max(np.abs(remapped - got)) < 0.5
    # the corners and edges are inside (pixel centres at integers)
    corners = sample_bilinear(image, [[0, 0], [79, 59], [79, 0], [0, 59]])
    np.testing.assert_allclose(corners, [image[0, 0], image[59, 79], image[0, 79], image[59, 0]])


def test_outside_nan_and_poisoning():
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    image[1, 1] = np.nan
    out = sample_bilinear(image, [[-0.1, 0], [3.01, 1], [np.nan, 1], [0.5, 0.5], [2.5, 0.0]])
    assert np.isnan(out[:4]).all()  # outside, outside, not finite, next to the NaN pixel
    assert out[4] == pytest.approx(2.5)
    assert sample_bilinear(image, np.zeros((0, 2))).shape == (0,)


def test_border_value_and_replicate():
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert sample_bilinear(image, [[-5, 1]], outside=-1.0)[0] == -1.0
    assert sample_bilinear(image, [[-5, 1]], outside="replicate")[0] == image[1, 0]
    assert sample_bilinear(image, [[10, 10]], outside="replicate")[0] == image[2, 3]
    with pytest.raises(ValueError):
        sample_bilinear(np.zeros((3, 4, 3)), [[0, 0]])


def test_the_fast_path_is_opencv_remap_with_the_same_borders():
    rng = np.random.default_rng(5)
    image = rng.normal(0.0, 10.0, (40, 50)).astype(np.float32)
    uv = rng.uniform([-5, -5], [55, 45], (9000, 2))  # more than one 4096-wide map row
    fast = sample_bilinear(image, uv, outside=-7.0, exact=False)
    exact = sample_bilinear(image, uv, outside=-7.0)
    inside = (uv[:, 0] <= 48.9) & (uv[:, 1] <= 38.9) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0)
    np.testing.assert_allclose(fast[inside], exact[inside], atol=0.05 * 10.0 * 4)
    assert (fast[(uv[:, 0] < -1.5) | (uv[:, 1] > 40.5)] == -7.0).all()
    replicate = sample_bilinear(image, [[-20.0, 3.0], [70.0, 39.0]], outside="replicate", exact=False)
    np.testing.assert_allclose(replicate, [image[3, 0], image[39, 49]])
    assert sample_bilinear(image, np.zeros((0, 2)), exact=False).shape == (0,)
