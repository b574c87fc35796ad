"""Object masks for light-box images (turntable rig, tuber studio).

A light box gives a plain background, so colour rules separate the object well:

- ``yellow``: CIELAB b* above a threshold (the tuber studio used b* > 15: potato skin is yellow-brown,
  the light box is neutral grey/white);
- ``green``: HSV hue within a band (plants: 35-100 on OpenCV's 0-180 hue scale) with enough
  saturation and value to exclude grey shadows;
- ``not_background``: CIELAB distance from the background colour, estimated from the image border,
  above a threshold (catches pots, soil and anything that is not the light box).

These rules suit a known light box (the tuber studio's own data); the turntable pipeline uses only
``not_background`` (learnt from the image border) and learns the object's colours from each run
(``learn_scene_colours``, seeded by geometry in host.turntable_masks): no palette constant decides what
the object is.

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


# ------------------------------------------------------------------------------------------------
# masks learnt from the scene: colour classes seeded by geometric labels, no palette constants


def lab_features(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) CIELAB features of RGB pixels with lightness halved: shading moves L far more than it
    moves a*/b*, so a shaded part of the object stays near its lit part."""
    lab = cv2.cvtColor(
        np.asarray(rgb, np.uint8).reshape(-1, 1, 3).astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB
    )
    lab = lab.reshape(-1, 3)
    lab[:, 0] *= 0.5
    return lab


@dataclass
class SceneColours:
    """Two Gaussian mixtures in Lab, learnt from one run: ``object`` (seeded where the object's sparse
    3D points project) and ``other`` (pixels no ray of which can meet the object: table, background).
    A pixel is object when the object model explains it better, or when the other model cannot explain
    it at all (a colour of the object that no seed covered, e.g. the plain side of a pot)."""

    object_model: object
    other_model: object
    novelty_log_lik: float  # below this the "other" model does not explain a pixel
    object_samples: int
    other_samples: int
    _table: np.ndarray | None = None

    def _decide(self, rgb_pixels: np.ndarray) -> np.ndarray:
        features = lab_features(rgb_pixels)
        other = self.other_model.score_samples(features)
        obj = self.object_model.score_samples(features)
        return (obj > other) | (other < self.novelty_log_lik)

    def object_score(self, rgb_pixels: np.ndarray) -> np.ndarray:
        """Boolean: which of the (N, 3) RGB pixels are object (decided once per 6-bit colour cell,
        then looked up: a run has millions of pixels but far fewer colours)."""
        if len(rgb_pixels) == 0:
            return np.zeros(0, bool)
        if self._table is None:
            levels = np.arange(64, dtype=np.uint8) * 4 + 2
            grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
            self._table = self._decide(grid)
        cells = np.asarray(rgb_pixels, np.uint8).reshape(-1, 3) >> 2
        index = (cells[:, 0].astype(np.int32) << 12) | (cells[:, 1].astype(np.int32) << 6) | cells[:, 2]
        return self._table[index]


def learn_scene_colours(
    object_pixels: np.ndarray,
    other_pixels: np.ndarray,
    seed: int = 0,
    max_samples: int = 20000,
    sure_other: np.ndarray | None = None,
) -> SceneColours:
    """Fit :class:`SceneColours` to RGB samples of the two geometric classes. ``sure_other``: more
    "other" samples that geometry puts off the object (kept whatever the object model says of them)."""
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(seed)
    if len(object_pixels) < 50 or len(other_pixels) < 200:
        raise ReconstructionError(
            f"masks/colours: too few geometric seeds to learn the scene's colours "
            f"({len(object_pixels)} object, {len(other_pixels)} other pixels)"
        )

    def subsample(pixels):
        pixels = np.asarray(pixels).reshape(-1, 3)
        if len(pixels) > max_samples:
            pixels = pixels[rng.choice(len(pixels), max_samples, replace=False)]
        return lab_features(pixels)

    obj, other = subsample(object_pixels), subsample(other_pixels)
    object_model = GaussianMixture(4, covariance_type="full", reg_covar=1.0, random_state=seed).fit(obj)
    # the "other" seeds may hold a little of the object (a leaf over the table's far edge): drop the
    # samples the object model explains as well as its own typical pixel
    typical = np.percentile(object_model.score_samples(obj), 10)
    cleaner = other[object_model.score_samples(other) < typical]
    other = cleaner if len(cleaner) >= 200 else other
    if sure_other is not None and len(sure_other):
        other = np.concatenate([other, subsample(sure_other)])
    other_model = GaussianMixture(4, covariance_type="full", reg_covar=1.0, random_state=seed).fit(other)
    # the 0.2 % tail of the other class's own pixels: sensor noise and anti-aliased edges stay inside
    novelty = float(np.percentile(other_model.score_samples(other), 0.2)) - 3.0
    return SceneColours(object_model, other_model, novelty, len(obj), len(other))


def clean_object_mask(
    raw: np.ndarray,
    *,
    open_radius: int,
    fill_holes: bool,
    keep_fraction: float,
    link_px: int = 0,
    seeds: np.ndarray | None = None,
    link_within: np.ndarray | None = None,
) -> np.ndarray:
    """Opening (drops structures thinner than ``2 open_radius + 1`` px: a pin under a tuber), closing,
    components of at least ``keep_fraction`` of the largest, optional hole filling. ``link_px``: also
    keep the smaller components that reach a kept one across gaps of up to ``2 link_px`` pixels, chain
    by chain (a leaf seen edge-on is thinner than a pixel and comes out as a dotted line of 1-3 pixel
    fragments; each is far under ``keep_fraction``, yet together they are the leaf). ``seeds``: pixels
    known to be object (where its sparse points project): the components they touch are kept too,
    whatever their size (a leaf seen edge-on whose base is hidden links to nothing else).
    ``link_within``: where links and seeds may keep fragments (where the colour decision is clean:
    against a light box; over a table of a colour near the object's the decision is speckled, links
    would chain the speckles into one field and a wrong match's point would keep a speck)."""
    mask = np.asarray(raw, np.uint8)
    if open_radius > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(open_radius))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(1))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return np.zeros(mask.shape, bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    kept = np.isin(labels, 1 + np.flatnonzero(areas >= keep_fraction * areas.max()))
    if seeds is not None:
        seeds = np.asarray(seeds, bool) if link_within is None else np.asarray(seeds, bool) & link_within
        touched = np.unique(labels[seeds])
        kept |= np.isin(labels, touched[touched > 0])
    if link_px > 0:
        linkable = (mask > 0) if link_within is None else (mask > 0) & np.asarray(link_within, bool)
        kept |= linked_to(linkable, kept, link_px)
    return _fill_holes(kept) if fill_holes else kept


def linked_to(mask: np.ndarray, core: np.ndarray, link_px: int) -> np.ndarray:
    """The pixels of ``mask`` whose component reaches ``core`` through gaps of at most ``2 link_px``
    pixels (the components of the mask dilated by ``link_px`` that hold a core pixel)."""
    bridged = cv2.dilate(mask.astype(np.uint8), _disk(link_px))
    _, labels = cv2.connectedComponents(bridged, connectivity=8)
    reached = np.unique(labels[core])
    return mask & np.isin(labels, reached[reached > 0])


def points_outside_share(mask: np.ndarray, pixels: np.ndarray, tolerance_px: float = 1.5) -> float:
    """Share of projected points (N, 2 pixel coordinates) that fall more than ``tolerance_px`` outside
    the mask (points off the image count as outside)."""
    if len(pixels) == 0:
        return 0.0
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    u, v = np.round(pixels[:, 0]).astype(int), np.round(pixels[:, 1]).astype(int)
    inside = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
    far = np.ones(len(pixels), bool)
    far[inside] = distance[v[inside], u[inside]] > tolerance_px
    return float(far.mean())


def grow_to_contain(
    mask: np.ndarray,
    pixels: np.ndarray,
    allowed: np.ndarray,
    max_share: float = 0.01,
    max_steps: int = 6,
    hopeless_share: float = 0.1,
) -> tuple[np.ndarray, int, float, float]:
    """A mask that leaves object points outside is too tight: dilate it (within ``allowed``) two pixels
    at a time until at most ``max_share`` of them is outside. One that leaves more than
    ``hopeless_share`` outside is not tight but wrong (or the points are): left as it is, for the
    caller to flag. Only the growth that brought points in is kept: the mask of the last step that
    took a point inside, the steps after it undone. A point that 12 px of growth never reaches lies
    far from the mask (a stray match, or a part the masks lost, which the hull's own checks count);
    growth towards it lands on background only, and counting it as "had to grow 12 px" flagged good
    plants (seeds 3049 and 3054: one point of 66 and of 105 outside before and after 12 px). Returns
    (mask, pixels grown, share before, share after)."""
    before = share = points_outside_share(mask, pixels)
    kept, kept_px, kept_share = mask, 0, before
    grown = 0
    while max_share < share <= hopeless_share and grown < 2 * max_steps:
        mask = (cv2.dilate(mask.astype(np.uint8), _disk(2)) > 0) & allowed
        grown += 2
        share = points_outside_share(mask, pixels)
        if share < kept_share:  # this step took points in: the growth so far was needed
            kept, kept_px, kept_share = mask, grown, share
    return kept, kept_px, before, kept_share


def fill_small_holes(mask: np.ndarray, max_px: int) -> np.ndarray:
    """``mask`` with its holes of at most ``max_px`` pixels filled: specks of a textured surface that
    the colours gave to the background (a grey pot's dark flecks over a black table, seed 3061: the
    hull's lower wall came out pitted, no longer round, and the pot was not trusted). Larger holes
    stay: a plant's leaves and stem enclose real background."""
    mask = np.asarray(mask, bool)
    holes = _fill_holes(mask) & ~mask
    count, labels, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=4)
    if count <= 1:
        return mask
    small = 1 + np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] <= max_px)
    return mask | np.isin(labels, small)
