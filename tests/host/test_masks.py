"""host.masks on synthetic light-box images with known object outlines."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.masks import PLANT_MASK, TUBER_MASK, MaskConfig, object_mask, rule_masks, save_mask_overlay


def _light_box(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = np.full((240, 320, 3), 225, np.float32)
    image += rng.normal(0, 2.0, image.shape)
    return image


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_yellow_tuber_on_grey_box_is_found_with_its_outline():
    image = _light_box()
    truth = np.zeros(image.shape[:2], np.uint8)
    cv2.ellipse(truth, (160, 120), (70, 45), 20, 0, 360, 1, -1)
    image[truth > 0] = (200, 160, 90)  # potato skin, b* about 35
    image[118:122, 150:170] = (120, 95, 60)  # a dark eye inside: filled as a hole if the rule misses it
    mask = object_mask(np.clip(image, 0, 255).astype(np.uint8), TUBER_MASK)
    assert _iou(mask, truth > 0) > 0.97


def test_green_rule_keeps_separate_leaves_and_drops_grey_shadow():
    image = _light_box(1)
    truth = np.zeros(image.shape[:2], np.uint8)
    cv2.ellipse(truth, (100, 100), (40, 12), 30, 0, 360, 1, -1)
    cv2.ellipse(truth, (220, 90), (35, 10), -40, 0, 360, 1, -1)
    image[truth > 0] = (60, 120, 40)
    cv2.circle(image, (160, 200), 30, (150, 150, 150), -1)  # neutral shadow: not a plant
    mask = object_mask(np.clip(image, 0, 255).astype(np.uint8), PLANT_MASK)
    assert _iou(mask, truth > 0) > 0.95
    assert not mask[200, 160]


def test_not_background_rule_takes_the_border_colour_as_background():
    image = _light_box(2)
    cv2.rectangle(image, (100, 60), (200, 180), (90, 60, 50), -1)  # brown pot
    config = MaskConfig(rules=("not_background",))
    raw = rule_masks(np.clip(image, 0, 255).astype(np.uint8), config)["not_background"]
    assert raw[120, 150] and not raw[10, 10]


def test_empty_light_box_is_an_error_not_an_empty_mask():
    with pytest.raises(ReconstructionError, match="masks: no object"):
        object_mask(np.clip(_light_box(3), 0, 255).astype(np.uint8), TUBER_MASK)


def test_bad_config_and_bad_image_are_refused():
    with pytest.raises(ValueError):
        MaskConfig(rules=("purple",))
    with pytest.raises(ValueError):
        object_mask(np.zeros((10, 10), np.uint8), TUBER_MASK)


def test_overlay_picture_is_written(tmp_path):
    image = np.clip(_light_box(), 0, 255).astype(np.uint8)
    mask = np.zeros(image.shape[:2], bool)
    mask[50:100, 50:100] = True
    path = save_mask_overlay(image, mask, tmp_path / "overlay.png")
    shown = cv2.imread(str(path))
    assert shown.shape == image.shape and shown[10, 10].mean() < 100  # background dimmed
