"""Canopy means as area means of the canopy the colour camera sees, not of the points that survived.

The points that get a temperature are not an even sample of the canopy: the thermal camera, 12-20 cm
beside the colour camera, does not see the edge of the view the colour camera sees, nor the lower
leaves hidden behind upper ones from its side; the outlier filter and the k-means drop more points in
some places than others. Plants differ in water status by several degrees, so a plain mean over the
surviving points leans towards the plants that kept more of theirs (on one gantry capture a cool plant
that lost a third of its points moved the canopy CWSI by +0.012).

So the canopy is cut into strata: small tiles of the left image (``area_tile_thermal_px`` thermal
pixels wide), split again by plant (connected canopy region). Each stratum counts with the canopy area
it has in the left image (every canopy pixel with dense stereo depth, footprint depth^2) and the mean of
its own points that got a temperature; a stratum without any such point is filled in from the measured
strata of its plant (water status is a plant's). A plant without any point (beyond the thermal view,
which is narrower than the colour camera's) is unmeasured: the canopy share of the measured plants and
the least-measured plant's directly measured share are self-checks (``canopy_area_measured``,
``min_plant_area_measured``). How far all this moves the mean from the plain point mean says how much
the result rests on filling in (``area_weighting_shift_cwsi``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class AreaWeights:
    weights: np.ndarray  # per point: its footprint scaled up to stand for its stratum's unseen area
    measured_share: float  # canopy area (depth^2 weighted) of the plants that have a temperature
    min_plant_measured: float  # of those plants, the lowest share of its area measured directly
    strata: int  # canopy strata in the left image
    strata_measured: int


def stratum_image(canopy: np.ndarray, plant_labels: np.ndarray, tile_px: int) -> np.ndarray:
    """(h, w) int64 stratum of each canopy pixel (tile x plant), -1 outside the canopy."""
    h, w = canopy.shape
    tile_px = max(1, int(tile_px))
    rows, cols = np.indices((h, w))
    tiles_per_row = (w + tile_px - 1) // tile_px
    tile = (rows // tile_px) * tiles_per_row + cols // tile_px
    labels = plant_labels.astype(np.int64)
    stratum = tile * (int(labels.max()) + 1) + labels
    return np.where(canopy, stratum, -1)


def canopy_area_weights(
    strata: np.ndarray,
    plant_labels: np.ndarray,
    depth_m: np.ndarray,
    pixels: np.ndarray,
    point_depth_m: np.ndarray,
    min_plant_share: float = 0.01,
) -> AreaWeights:
    """Weights that make a weighted mean over ``pixels`` (row, col of the points that got a
    temperature, depths ``point_depth_m``) the area mean over the canopy of the measured plants.

    Each stratum's points stand for the stratum's area; a stratum without any point is filled in from
    the measured strata of its own plant (one water status per plant); a plant with no point at all is
    unmeasured area. ``strata`` is ``stratum_image``; ``depth_m`` the left view's dense depth (NaN/0
    where unknown); plants under ``min_plant_share`` of the canopy area do not count for
    ``min_plant_measured``."""
    known = (strata >= 0) & np.isfinite(depth_m) & (depth_m > 0)
    ids, first, inverse = np.unique(strata[known], return_index=True, return_inverse=True)
    area = np.bincount(inverse, weights=depth_m[known].astype(np.float64) ** 2, minlength=len(ids))
    plant_of = plant_labels[known].astype(np.int64)[first]  # the plant of each stratum
    footprint = np.maximum(np.asarray(point_depth_m, float), 1e-3) ** 2
    point_strata = strata[pixels[:, 0], pixels[:, 1]] if len(pixels) else np.zeros(0, np.int64)
    slot = np.clip(np.searchsorted(ids, point_strata), 0, max(len(ids) - 1, 0))
    in_known = ids[slot] == point_strata if len(ids) else np.zeros(len(pixels), bool)
    seen = np.bincount(slot[in_known], weights=footprint[in_known], minlength=len(ids))
    measured = seen > 0
    plants = int(plant_of.max()) + 1 if len(ids) else 0
    plant_area = np.bincount(plant_of, weights=area, minlength=plants)
    plant_measured = np.bincount(plant_of[measured], weights=area[measured], minlength=plants)
    fill = np.divide(plant_area, plant_measured, out=np.zeros(plants), where=plant_measured > 0)
    weights = footprint.copy()  # a point in a stratum without dense depth (a fill hole) keeps its own
    k = slot[in_known]
    weights[in_known] = footprint[in_known] * area[k] / seen[k] * fill[plant_of[k]]
    total = float(area.sum())
    counted = (plant_measured > 0) & (plant_area >= min_plant_share * total)
    return AreaWeights(
        weights=weights,
        measured_share=float(plant_area[plant_measured > 0].sum() / total) if total > 0 else 0.0,
        min_plant_measured=float((plant_measured[counted] / plant_area[counted]).min())
        if counted.any()
        else 0.0,
        strata=int(len(ids)),
        strata_measured=int(measured.sum()),
    )


def dense_depth_m(disparity: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """Depth (m) of a dense disparity map; NaN where it has none."""
    d = np.asarray(disparity, np.float64)
    valid = np.isfinite(d) & (d > 0.5)
    return np.where(valid, focal_px * baseline_m / np.where(valid, d, 1.0), np.nan)


def edge_distance_px(points_thermal_px: np.ndarray, canopy_in_thermal: np.ndarray) -> np.ndarray:
    """Per point, its distance (thermal pixels) to the nearest non-canopy thermal pixel where its
    temperature was sampled: a sample within about a pixel of the edge mixes leaf with soil."""
    import cv2

    inside = np.pad(canopy_in_thermal.astype(np.uint8), 1)  # the image border counts as an edge
    distance = cv2.distanceTransform(inside, cv2.DIST_L2, 5)[1:-1, 1:-1]
    th, tw = canopy_in_thermal.shape
    cells = np.rint(np.asarray(points_thermal_px)).astype(np.int64)
    x = np.clip(cells[:, 0], 0, tw - 1) if len(cells) else np.zeros(0, np.int64)
    y = np.clip(cells[:, 1], 0, th - 1) if len(cells) else np.zeros(0, np.int64)
    return distance[y, x]
