"""A tuber mask peeled in to the image's edge (host.tuber_masks.peel_to_edge) where a colour model let
in table of about a skin patch's colour at the outline (seed 3200: 2 px all round, +1.7 / +2.0 mm on the
long axes, trusted), and the check that measures how much of an outline lies off the edge
(off_edge_share, host.turntable_checks.check_outline_off_edge)."""

from __future__ import annotations

import cv2
import numpy as np

from host.tuber_masks import off_edge_share, peel_to_edge
from host.turntable import TurntableOptions
from host.turntable_checks import check_outline_off_edge

SHAPE = (240, 320)
TABLE = np.array([120.0, 128.0, 122.0])


def _scene(seed: int = 0):
    """(image, true silhouette): a textured purple ellipse (dark spots, a grey patch at its outline)
    on a flat grey-green table."""
    rng = np.random.default_rng(seed)
    truth = np.zeros(SHAPE, np.uint8)
    cv2.ellipse(truth, (160, 120), (80, 55), 0, 0, 360, 1, -1)
    truth = truth > 0
    image = np.empty((*SHAPE, 3), np.float64)
    image[:] = TABLE
    spots = cv2.GaussianBlur(rng.normal(0, 1, SHAPE), (0, 0), 2.0)
    skin = np.array([140.0, 60.0, 110.0]) + 40.0 * spots[..., None] / spots.std()
    image[truth] = skin[truth]
    patch = np.zeros(SHAPE, np.uint8)
    cv2.circle(patch, (100, 160), 22, 1, -1)
    image[truth & (patch > 0)] = [105.0, 100.0, 95.0]  # soil-grey, close to the table
    image += rng.normal(0.0, 2.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), truth


def _bulged(truth: np.ndarray, px: int, rng) -> np.ndarray:
    """The true mask with blobs of table (up to ``px`` deep) let in round a third of its outline."""
    mask = truth.copy()
    ys, xs = np.nonzero(truth ^ (cv2.erode(truth.astype(np.uint8), np.ones((3, 3))) > 0))
    for i in rng.choice(len(ys), 40, replace=False):
        if xs[i] < 160:  # the left half's outline
            cv2.circle(mask.view(np.uint8), (int(xs[i]), int(ys[i])), int(rng.integers(3, px + 1)), 1, -1)
    return mask > 0


def test_table_let_in_at_the_outline_is_peeled_to_the_edge():
    image, truth = _scene()
    mask = _bulged(truth, 7, np.random.default_rng(1))
    extra = (mask & ~truth).sum()
    assert extra > 400
    before = off_edge_share(image, mask, 16)
    assert before > 0.1  # what the pipeline's check flags
    peeled, removed = peel_to_edge(image, mask)
    assert removed > 0
    assert (peeled & ~truth).sum() < 0.4 * extra  # most of the table is gone
    assert (truth & ~peeled).sum() < 0.2 * extra  # and little of the object with it
    assert not (peeled & ~mask).any()  # only ever peels
    assert off_edge_share(image, peeled, 16) < 0.5 * before


def test_an_outline_on_its_edge_is_left_alone():
    image, truth = _scene(seed=2)
    peeled, removed = peel_to_edge(image, truth)
    assert removed < 0.01 * truth.sum()  # the spots and the patch inside are no edge to peel to
    assert off_edge_share(image, truth, 16) <= 0.05


def test_the_check_flags_a_wide_outline_and_passes_a_good_one():
    image, truth = _scene(seed=3)
    options = TurntableOptions()
    quality: list[str] = []
    good = check_outline_off_edge({"v": image}, {"v": truth}, options, quality, every=1)
    assert quality == [] and good["off_edge_share_median"] <= options.max_outline_off_edge_share
    wide = _bulged(truth, 7, np.random.default_rng(4))
    figures = check_outline_off_edge({"v": image}, {"v": wide}, options, quality, every=1)
    assert figures["off_edge_share_median"] > options.max_outline_off_edge_share
    assert len(quality) == 1 and "too large" in quality[0]


def test_a_soil_patch_at_the_outline_holding_the_objects_points_is_kept():
    """A patch of the table's colour on the skin at the outline looks like table let in (flat colour,
    a strong edge inside): the object's sparse points on it keep it (seed 3102)."""
    image, truth = _scene(seed=5)
    patch = np.zeros(SHAPE, np.uint8)
    cv2.circle(patch, (73, 120), 13, 1, -1)  # 6 px deep into the left end of the outline
    on_patch = truth & (patch > 0)
    image[on_patch] = np.clip(TABLE + np.random.default_rng(6).normal(0, 2.0, (on_patch.sum(), 3)), 0, 255)
    unguided, _ = peel_to_edge(image, truth)
    assert (on_patch & ~unguided).sum() > 0.3 * on_patch.sum()  # without the points it is peeled
    ys, xs = np.nonzero(on_patch)
    points = np.column_stack([xs, ys])[:: max(1, len(xs) // 30)].astype(float)
    guided, _ = peel_to_edge(image, truth, points_uv=points)
    assert (on_patch & ~guided).sum() < 0.1 * on_patch.sum()


def test_a_shaded_underside_unlike_the_table_is_kept():
    """A shaded underside darkens slowly (no edge at the outline) to a colour that is not the table's:
    it is the object's, and stays (seed 3228: peeled, volume -2.1 % -> -3.8 %, unflagged)."""
    image, truth = _scene(seed=7)
    inner = cv2.distanceTransform(truth.astype(np.uint8), cv2.DIST_L2, 5)
    lower = np.indices(SHAPE)[0] > 150
    shade = truth & lower & (inner <= 6)
    # flat, a little darker than the table: a weak step at the outline, the skin's edge inside it
    image[shade] = np.clip(TABLE - 25.0 + np.random.default_rng(8).normal(0, 2.0, (shade.sum(), 3)), 0, 255)
    unguided, _ = peel_to_edge(image, truth, max_table_delta_e=1e9)
    assert (shade & ~unguided).sum() > 0.5 * shade.sum()  # by the edges alone it is peeled
    peeled, _ = peel_to_edge(image, truth)
    assert (shade & ~peeled).sum() < 0.1 * shade.sum()
