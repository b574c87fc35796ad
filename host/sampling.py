"""The host's one bilinear image sampler.

``sample_bilinear(image, uv)`` reads a float image at sub-pixel (x, y) positions (pixel centres at
integers, OpenCV's convention) in float64 arithmetic. Positions outside the image give ``outside``
(NaN by default, or a value), or with ``outside="replicate"`` the nearest edge pixel's value. A NaN
pixel poisons the samples next to it, so a missing temperature is never blended into a valid one.
By default it is exact; ``exact=False`` goes through ``cv2.remap`` instead, which rounds positions to
1/32 px and is several times faster on millions of samples (the visual hull samples every view's
distance transform at every grid node). The thermal fusion samples temperatures across 0.1 degC
gradients, where that rounding is visible, so it stays exact.
"""

from __future__ import annotations

import cv2
import numpy as np


def sample_bilinear(
    image: np.ndarray, uv: np.ndarray, *, outside: float | str = float("nan"), exact: bool = True
) -> np.ndarray:
    """Samples (float32, length N) of a 2-D image at (N, 2) x, y positions."""
    if image.ndim != 2:
        raise ValueError(f"sample_bilinear samples one channel, not an image of shape {image.shape}")
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not exact:
        return _remapped(image, uv, outside)
    h, w = image.shape
    x, y = uv[:, 0], uv[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    if outside == "replicate":
        x = np.clip(np.where(finite, x, 0.0), 0, w - 1)
        y = np.clip(np.where(finite, y, 0.0), 0, h - 1)
        inside = finite
        fill = float("nan")
    else:
        inside = finite & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        fill = float(outside)
    out = np.full(len(uv), fill, np.float32)
    if not inside.any():
        return out
    x, y = x[inside], y[inside]
    # the last row/column: step back one cell so x0 + 1 exists (fx = 1 then picks the edge pixel)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    img = np.asarray(image, np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    out[inside] = (top * (1 - fy) + bottom * fy).astype(np.float32)
    return out


def _remapped(image: np.ndarray, uv: np.ndarray, outside: float | str) -> np.ndarray:
    """``cv2.remap`` over the positions laid out as rows of 4096 (its maps are images)."""
    count, width = len(uv), 4096
    rows = max(1, -(-count // width))
    map_u = np.full(rows * width, -10.0, np.float32)
    map_v = np.full(rows * width, -10.0, np.float32)
    map_u[:count], map_v[:count] = uv[:, 0], uv[:, 1]
    if outside == "replicate":
        border = {"borderMode": cv2.BORDER_REPLICATE}
    else:
        border = {"borderMode": cv2.BORDER_CONSTANT, "borderValue": float(outside)}
    values = cv2.remap(
        image, map_u.reshape(rows, width), map_v.reshape(rows, width), cv2.INTER_LINEAR, **border
    )
    return values.reshape(-1)[:count]
