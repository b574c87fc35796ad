"""Object masks for light-box images (turntable rig, tuber studio).

A light box gives a plain background, so colour rules separate the object well:

- ``yellow``: CIELAB b* above a threshold (the tuber studio used b* > 15: potato skin is yellow-brown,
  the light box is neutral grey/white);
- ``green``: HSV hue within a band (plants: 35-100 on OpenCV's 0-180 hue scale) with enough
  saturation and value to exclude grey shadows;
- ``not_background``: CIELAB distance from the background colour, estimated from the image border,
  above a threshold (catches pots, soil and anything that is not the light box).

The rules selected in ``MaskConfig.rules`` are OR-ed, then cleaned by morphological opening/closing,
hole filling and keeping the largest connected component (plus any component larger than
``keep_fraction`` of it, for plants whose leaves separate in the silhouette).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from agent.errors import ReconstructionError

__all__ = [
    "MaskConfig",
    "TUBER_MASK",
    "PLANT_MASK",
    "POTTED_PLANT_MASK",
    "object_mask",
    "rule_masks",
    "save_mask_overlay",
]

RULES = ("yellow", "green", "not_background")


@dataclass(frozen=True)
class MaskConfig:
    rules: tuple[str, ...] = ("not_background",)
    min_b_star: float = 15.0  # yellow: CIELAB b* (real units, -128..127)
    hue_range: tuple[int, int] = (35, 100)  # green: OpenCV hue 0-180
    min_saturation: int = 40  # green: 0-255
    min_value: int = 30  # green: 0-255
    background_delta_e: float = 18.0  # not_background: CIELAB distance from the border colour
    border_width: int = 8  # pixels of the image border sampled for the background colour
    open_radius: int = 1
    close_radius: int = 2
    fill_holes: bool = True
    keep_fraction: float = 0.05  # keep components at least this fraction of the largest one
    min_area_fraction: float = 0.0005  # fewer object pixels than this fraction of the image: error

    def __post_init__(self) -> None:
        unknown = [r for r in self.rules if r not in RULES]
        if unknown or not self.rules:
            raise ValueError(f"mask rules must be among {RULES}, got {self.rules}")


TUBER_MASK = MaskConfig(rules=("yellow", "not_background"))
PLANT_MASK = MaskConfig(rules=("green",))
POTTED_PLANT_MASK = MaskConfig(rules=("green", "not_background"))


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _border_pixels(image: np.ndarray, width: int) -> np.ndarray:
    return np.concatenate(
        [
            image[:width].reshape(-1, image.shape[2]),
            image[-width:].reshape(-1, image.shape[2]),
            image[:, :width].reshape(-1, image.shape[2]),
            image[:, -width:].reshape(-1, image.shape[2]),
        ]
    )


def rule_masks(rgb: np.ndarray, config: MaskConfig) -> dict[str, np.ndarray]:
    """The raw (uncleaned) boolean mask of each rule in ``config.rules``."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"masks want an RGB uint8 image, got {rgb.dtype} {rgb.shape}")
    out = {}
    lab = None
    if "yellow" in config.rules or "not_background" in config.rules:
        # float Lab in real units: L 0-100, a*/b* about -128..127
        lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    if "yellow" in config.rules:
        out["yellow"] = lab[..., 2] > config.min_b_star
    if "green" in config.rules:
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        low, high = config.hue_range
        out["green"] = (
            (hsv[..., 0] >= low)
            & (hsv[..., 0] <= high)
            & (hsv[..., 1] >= config.min_saturation)
            & (hsv[..., 2] >= config.min_value)
        )
    if "not_background" in config.rules:
        background = np.median(_border_pixels(lab, config.border_width), axis=0)
        out["not_background"] = np.linalg.norm(lab - background, axis=2) > config.background_delta_e
    return out


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    # flood the background from the border; whatever it cannot reach is a hole
    padded = np.pad(mask.astype(np.uint8), 1)
    flood = padded.copy()
    seeds = np.zeros((padded.shape[0] + 2, padded.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, seeds, (0, 0), 1)
    holes = flood == 0
    return (padded.astype(bool) | holes)[1:-1, 1:-1]


def object_mask(rgb: np.ndarray, config: MaskConfig = TUBER_MASK) -> np.ndarray:
    """Boolean object mask of one light-box image (True = object)."""
    raw = np.zeros(np.asarray(rgb).shape[:2], dtype=bool)
    for mask in rule_masks(rgb, config).values():
        raw |= mask
    mask = raw.astype(np.uint8)
    if config.open_radius > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(config.open_radius))
    if config.close_radius > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(config.close_radius))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1 or stats[1:, cv2.CC_STAT_AREA].max() < config.min_area_fraction * mask.size:
        raise ReconstructionError(
            f"masks: no object found (rules {config.rules}); wrong mask settings or an empty light box?"
        )
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep_labels = 1 + np.flatnonzero(areas >= config.keep_fraction * areas.max())
    mask = np.isin(labels, keep_labels)
    if config.fill_holes:
        mask = _fill_holes(mask)
    return mask


def masks_for_images(images: Iterable[np.ndarray], config: MaskConfig) -> list[np.ndarray]:
    return [object_mask(image, config) for image in images]


def save_mask_overlay(rgb: np.ndarray, mask: np.ndarray, path: Path) -> Path:
    """PNG of the image with the background dimmed and the mask outline drawn."""
    shown = np.asarray(rgb).copy()
    shown[~mask] = (shown[~mask] * 0.3).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(shown, contours, -1, (255, 0, 0), 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(shown, cv2.COLOR_RGB2BGR)):
        raise ReconstructionError(f"masks: could not write {path}")
    return path
