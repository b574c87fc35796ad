"""Image helpers of the fusion: canopy by HSV, sharpening, greenness, masked SSIM."""

from __future__ import annotations

import cv2
import numpy as np

from host.thermal.config import ThermalConfig


def canopy_mask(rgb: np.ndarray, config: ThermalConfig) -> np.ndarray:
    """Boolean canopy mask of an RGB image from the HSV thresholds."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # OpenCV: H 0-179 (degrees / 2), S and V 0-255
    lower = np.array([config.hue[0], config.sat_min, config.val_min], np.uint8)
    upper = np.array([config.hue[1], 255, 255], np.uint8)
    mask = cv2.inRange(hsv, lower, upper) > 0
    # drop speckle: an opening of 3 px keeps leaves, removes single green soil grains
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return mask


def sharpen_laplacian(gray: np.ndarray, amount: float, presmooth_sigma: float = 0.0) -> np.ndarray:
    """Laplacian sharpening I - amount * Laplacian(I), after an optional Gaussian pre-smoothing."""
    if presmooth_sigma > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), presmooth_sigma)
    lap = cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3)
    return np.clip(gray.astype(np.float32) - amount * lap, 0, 255).astype(np.uint8)


def excess_green(rgb: np.ndarray) -> np.ndarray:
    """2G - R - B on chromaticities: high on vegetation, ~0 on soil and grey surfaces."""
    f = rgb.astype(np.float32)
    total = f.sum(axis=2) + 1e-3
    r, g, b = f[..., 0] / total, f[..., 1] / total, f[..., 2] / total
    return 2.0 * g - r - b


def ssim_masked(a: np.ndarray, b: np.ndarray, mask: np.ndarray, sigma: float = 1.5) -> float:
    """Mean SSIM (Gaussian window) of two [0, 1] images over ``mask``."""
    c1, c2 = 0.01**2, 0.03**2
    blur = lambda x: cv2.GaussianBlur(x, (0, 0), sigma)  # noqa: E731
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a * mu_a
    var_b = blur(b * b) - mu_b * mu_b
    cov = blur(a * b) - mu_a * mu_b
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return float(ssim[mask].mean()) if mask.any() else -1.0


def _normalise(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    values = image[mask]
    if values.size == 0:
        return np.zeros_like(image, dtype=np.float32)
    lo, hi = np.percentile(values, [1, 99])
    return np.clip((image - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)
