"""The tuber mask's lower outline moved out to the image's edge (host.turntable_masks.
snap_lower_outline): a shaded underside about the table's colour, left out by a colour model, is
taken back up to its edge against the table; an outline already on its edge stays where it is."""

from __future__ import annotations

import cv2
import numpy as np

from host.turntable_masks import outline_edge_offset, snap_lower_outline

SHAPE = (240, 320)
TABLE = (38, 36, 40)


def _scene(shade_px: int, seed: int = 0):
    """(image, true silhouette, colour mask without the shaded band, scene mask): a lit ellipse on a
    dark table whose lower outline darkens gradually (over ``4 * shade_px`` px) to about the table's
    colour; the colour mask leaves out the outer ``shade_px`` of it."""
    rng = np.random.default_rng(seed)
    truth = np.zeros(SHAPE, np.uint8)
    cv2.ellipse(truth, (160, 110), (70, 50), 0, 0, 360, 1, -1)
    truth = truth > 0
    inner = cv2.distanceTransform(truth.astype(np.uint8), cv2.DIST_L2, 5)
    lower = np.indices(SHAPE)[0] > 130  # the underside: the lowest third
    light = np.where(lower, np.clip(inner / max(4 * shade_px, 1), 0.0, 1.0), 1.0)
    dark, lit = np.array([54.0, 45.0, 40.0]), np.array([200.0, 150.0, 90.0])
    image = np.empty((*SHAPE, 3), np.float64)
    image[:] = TABLE
    image[truth] = dark + light[truth][:, None] * (lit - dark)
    image += rng.normal(0.0, 1.5, image.shape)
    image = np.clip(image, 0, 255).astype(np.uint8)
    scene = np.ones(SHAPE, bool)
    scene[:20] = False  # a strip of light box at the top
    left_out = truth & lower & (inner <= shade_px)
    return image, truth, truth & ~left_out, scene


def test_a_shaded_underside_is_taken_back_to_its_edge():
    image, truth, mask, scene = _scene(shade_px=5)
    before = outline_edge_offset({"v": image}, {"v": mask}, {"v": scene}, every=1)["v"]
    assert before > 0.3  # what the pipeline's outline check flags
    snapped, added = snap_lower_outline(image, mask, scene)
    assert added > 0
    missed_before = (truth & ~mask).sum()
    missed_after = (truth & ~snapped).sum()
    assert missed_after < 0.5 * missed_before  # the outer ring of pixels straddles the edge
    assert (snapped & ~truth).sum() < 0.1 * missed_before  # grown to the edge, not past it
    assert not (mask & ~snapped).any()  # only ever grows
    assert outline_edge_offset({"v": image}, {"v": snapped}, {"v": scene}, every=1)["v"] < 0.7 * before


def test_an_outline_on_its_edge_is_left_alone():
    image, truth, _, scene = _scene(shade_px=0, seed=1)
    snapped, added = snap_lower_outline(image, truth, scene)
    assert added < 0.01 * truth.sum()
    assert (snapped ^ truth).sum() < 0.01 * truth.sum()


def test_the_upper_outline_and_the_light_box_are_not_snapped():
    image, truth, mask, scene = _scene(shade_px=5, seed=2)
    upper = mask.copy()
    upper[:95] &= cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8))[:95] > 0  # upper cut
    snapped, _ = snap_lower_outline(image, upper, scene)
    # the cut upper outline lies above the lower band: it stays cut
    assert (truth[:90] & ~snapped[:90]).sum() >= 0.9 * (truth[:90] & ~upper[:90]).sum()
    empty_scene = np.zeros(SHAPE, bool)
    assert snap_lower_outline(image, mask, empty_scene)[1] == 0
