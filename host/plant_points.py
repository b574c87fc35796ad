"""The sparse points of a posed potted plant that bound its masks (host.turntable_masks).

The object's points are trimmed of the outer 2 % on each axis (``object_points``: badly triangulated
points on weak texture would blow its box up to the whole table). A plant's points are not spread
like a tuber's: on fresh seed 3026 the pot held 2,380 of the 2,430 sparse points and the dark upper
plant (leaves at L* 26-33) the ~45 highest, all within the top 2 % in z: the trim took them, the box
stopped 131 mm under the plant's top and every mask lost the upper plant (height -138 mm). Wrong
matches beside a plant are refuted by the light box (host.turntable_masks.refuted_points) before
this; a point outside the central 96 % is dropped only when it also has fewer than ``MIN_NEIGHBOURS``
others within ``NEIGHBOUR_M`` (a stray triangulation): a run of points up a stem and along its
leaves is the plant.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError

__all__ = ["plant_points"]

NEIGHBOUR_M = 0.015
MIN_NEIGHBOURS = 3


def plant_points(points: np.ndarray, table) -> np.ndarray:
    """The points above the table top (``table``: host.turntable_masks.TableTop, its margin kept)
    inside the central 96 % on each axis (as ``object_points``) or, outside it, with at least
    ``MIN_NEIGHBOURS`` others within ``NEIGHBOUR_M`` (a sparse model's pot has few neighbours per
    point: the default plant at half size keeps 127 sparse points, inside the percentiles)."""
    points = np.asarray(points, np.float64)
    points = points[points[:, 2] > table.z + table.margin * table.unit]
    if len(points) < 20:
        raise ReconstructionError(f"masks/geometry: only {len(points)} sparse points on the object (need 20)")
    low, high = np.percentile(points, [2, 98], axis=0)
    central = np.all((points >= low) & (points <= high), axis=1)
    tree = cKDTree(points)
    counts = np.array([len(n) - 1 for n in tree.query_ball_point(points[~central], NEIGHBOUR_M * table.unit)])
    keep = central.copy()
    keep[np.flatnonzero(~central)[counts >= MIN_NEIGHBOURS]] = True
    return points[keep]
