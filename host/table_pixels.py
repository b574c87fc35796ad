"""The table top's own pixels in a posed plant run, found by geometry and taken out of the masks.

A pot of the table's colour defeats the colour mixtures of host.turntable_masks: on fresh seed 3032 a
grey pot (Lab 42.4, -0.6, 0.3) stood on a grey table (44.6, -2.1, 1.3; delta E 2.8), the object's box
(the leaves' spread plus its margin) hid 78-95 % of the table's ring from the "other" seeds, and every
view's mask held the table top (rim +88 mm, width +75 mm). Geometry says where the table is seen
bare: a pixel outside the image of the object's sparse points' convex hull (grown by a margin) has a
ray that meets no part of the object; inside the table top's image it sees the table top. Those
pixels teach the table's own colours (a mixture learnt from them, nothing else), and there a mask
pixel the table's model explains and the object's does not explain better is dropped. Leaf tips
beyond the sparse points stay: they are not of the table's colour (a leaf of exactly the table's
colour beyond every sparse point would be lost: the width's own check sees the tip's missing support).
"""

from __future__ import annotations

import cv2
import numpy as np

from host.masks import lab_features

__all__ = ["bare_table_pixels", "TableColours", "drop_bare_table"]

MARGIN_M = 0.002  # the object's points' hulls grown by this: leaf edges; 6 mm kept a 7 mm bulge of table at the pot's foot (3032: rim at 44 mm of 100), 2 mm none
SLAB_M = 0.02  # the object's points' hulls are taken in slabs this high
FOOT_M = 0.005  # its lowest points this far above its lowest, copied onto the table (the pot's foot)
MIN_BARE_PIXELS = 2000  # fewer bare table pixels over the run than this: nothing learnt, nothing dropped
# the object's points stop this far above the table: the column under their lowest slab is the object's
# (3049: 75 mm; a pot with points down its side stops within a slab of the table)
COLUMN_GAP_M = 0.03
COLUMN_POINTS = 8  # a slab with this many of the object's points is its body (fewer: stray matches)
TAIL_PERCENT = 1.0  # the table model's tail: a pixel scored below its own 1 % is not the table's colour


def bare_table_pixels(shape, pose: np.ndarray, matrix: np.ndarray, table, object_points: np.ndarray):
    """Boolean image: the table's pixels (its top and side: host.turntable_masks._table_regions)
    whose rays pass outside the object: outside the images of the convex hulls of its sparse points
    in horizontal slabs (``SLAB_M`` high, overlapping by half), grown by ``MARGIN_M`` at the table's
    depth. One hull of all the points would span the table beside the pot under the leaves' spread."""
    from host.turntable_masks import _table_regions, project

    table_image = _table_regions(shape, pose, matrix, table, side=False)[0]  # its top and side
    object_image = np.zeros(shape, np.uint8)
    slab = SLAB_M * table.unit
    # what stands on the table reaches down to it: its lowest points (within FOOT_M) copied onto the top
    # (the pot's foot below its lowest points is of the table's colour when the pot is)
    lowest = (
        object_points[object_points[:, 2] < object_points[:, 2].min() + FOOT_M * table.unit]
        if len(object_points)
        else None
    )
    if lowest is not None:
        object_points = np.vstack(
            [object_points, np.column_stack([lowest[:, :2], np.full(len(lowest), table.z)])]
        )
    column = _column_to_table(object_points, table)
    if column is not None:
        uv, _ = project(column, pose, matrix)
        cv2.fillConvexPoly(object_image, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    z = object_points[:, 2]
    for low in np.arange(z.min() - 0.5 * slab, z.max() + 0.5 * slab, 0.5 * slab) if len(z) else []:
        layer = object_points[(z >= low) & (z < low + slab)]
        if len(layer) >= 3:
            uv, _ = project(layer, pose, matrix)
            cv2.fillConvexPoly(object_image, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    depth = float(pose[2, 3])  # the table centre's depth
    margin_px = max(2, int(np.ceil(MARGIN_M * table.unit * matrix[0, 0] / max(depth, 1e-6))))
    grown = cv2.dilate(object_image, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1,) * 2))
    return table_image & (grown == 0)


def _column_to_table(object_points: np.ndarray, table) -> np.ndarray | None:
    """The lowest slab of the object's points that holds ``COLUMN_POINTS`` of them, with its copy on
    the table, as one solid (points whose convex hull in a view is its image), when that slab starts
    well above the table: a smooth pot gives SfM few features (seed 3049: a red pot dark in its
    light, no point below 75 mm of its 100; 3061: five between 5 and 80 mm), the slabs' hulls then
    leave its body out, and its body over the table's image was taken for bare table (3049: the
    hull's foot at 27 mm, the pot lost). Whatever stands on the table reaches down to it; None when
    the points reach the table (their own slabs then bound the object)."""
    above = object_points[object_points[:, 2] > table.z + 0.5 * FOOT_M * table.unit]  # not the copies
    if len(above) < COLUMN_POINTS:
        return None
    z = np.sort(above[:, 2])
    slab = SLAB_M * table.unit
    # the lowest z whose slab [z, z + slab) holds COLUMN_POINTS points
    counts = np.searchsorted(z, z + slab) - np.arange(len(z))
    full = np.flatnonzero(counts >= COLUMN_POINTS)
    if not len(full) or z[full[0]] - table.z < COLUMN_GAP_M * table.unit:
        return None
    bottom = z[full[0]]
    low = above[(above[:, 2] >= bottom) & (above[:, 2] < bottom + slab)]
    return np.vstack([low, np.column_stack([low[:, :2], np.full(len(low), table.z)])])


class TableColours:
    """A Lab mixture of the bare table's pixels and its own tail: which pixels are of the table's
    colour (and not better explained by the object's model)."""

    def __init__(self, pixels: np.ndarray, seed: int = 0, max_samples: int = 20000):
        from sklearn.mixture import GaussianMixture

        rng = np.random.default_rng(seed)
        pixels = np.asarray(pixels).reshape(-1, 3)
        if len(pixels) > max_samples:
            pixels = pixels[rng.choice(len(pixels), max_samples, replace=False)]
        features = lab_features(pixels)
        self.model = GaussianMixture(3, covariance_type="full", reg_covar=1.0, random_state=seed).fit(
            features
        )
        self.tail = float(np.percentile(self.model.score_samples(features), TAIL_PERCENT))
        self.samples = len(pixels)

    def table_like(self, rgb_pixels: np.ndarray, object_model) -> np.ndarray:
        features = lab_features(rgb_pixels)
        table = self.model.score_samples(features)
        return (table >= self.tail) & (table >= object_model.score_samples(features))


def drop_bare_table(
    raw: np.ndarray, image: np.ndarray, bare: np.ndarray, colours: TableColours, object_model
):
    """``raw`` (a colour decision, boolean image) without its bare-table pixels of the table's colour;
    returns (mask, pixels dropped)."""
    candidates = raw & bare
    if not candidates.any():
        return raw, 0
    drop = np.zeros(raw.shape, bool)
    drop[candidates] = colours.table_like(image[candidates], object_model)
    return raw & ~drop, int(drop.sum())
